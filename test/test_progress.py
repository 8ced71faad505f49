"""drisf_ros.progress: the one progress bar (tqdm) of replay, eval and demo."""

import io

from drisf_ros.progress import progress_bar


def test_bar_draws_label_count_total_and_the_last_steps_note():
    out = io.StringIO()
    bar = progress_bar(4, 'kitti', unit='frame', enabled=True, stream=out, min_interval=0.0)
    bar.set_postfix_str('frame 000001 0.4 s', refresh=False)
    bar.update()
    bar.update()
    bar.close()
    last = out.getvalue().split('\r')[-1]
    assert last.startswith('kitti:  50%') and '2/4' in last and 'frame 000001 0.4 s' in last
    assert out.getvalue().endswith('\n')


def test_disabled_or_not_a_terminal_writes_nothing():
    for enabled in (False, None):  # None: only on a terminal, and a StringIO is none
        quiet = io.StringIO()
        bar = progress_bar(None, enabled=enabled, stream=quiet)
        bar.update()
        bar.close()
        assert quiet.getvalue() == ''
