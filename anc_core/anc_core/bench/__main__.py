"""``python -m anc_core.bench``: ``make bench``'s core part."""

if __name__ == '__main__':
    import sys

    from anc_core.bench import main

    sys.exit(main())
