"""Progress bars redraw on a terminal and write rarely into a log."""

import io

from anc_core.progress import LOG_INTERVAL_S, progress_bar


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_bar_into_a_log_writes_at_most_every_log_interval():
    log = io.StringIO()
    with progress_bar(range(100_000), file=log, desc='work') as bar:
        assert bar.mininterval == LOG_INTERVAL_S
        for _ in bar:
            pass
    # the first draw and the final one, not one per redraw interval of a terminal
    assert log.getvalue().count('\r') <= 3
    assert '100000/100000' in log.getvalue()


def test_a_bar_on_a_terminal_redraws_as_tqdm_does():
    with progress_bar(range(10), file=_Terminal()) as bar:
        assert bar.mininterval < 1.0
    assert progress_bar(range(10), file=io.StringIO(), mininterval=0.5).mininterval == 0.5
