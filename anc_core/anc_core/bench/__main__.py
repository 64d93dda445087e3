"""``python -m anc_core.bench``: ``make bench``."""

import sys

from anc_core.bench import main

sys.exit(main())
