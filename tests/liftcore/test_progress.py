"""Progress bars (tqdm) of the long commands: off a terminal every redraw is a line of its own, and the
study's callback follows run_study's (done, total, note) counts."""

import io

from liftcore.progress import progress_bar, study_progress


def test_off_a_terminal_each_redraw_is_one_line():
    buf = io.StringIO()
    with progress_bar(4, "upload", unit="file", stream=buf) as bar:
        for _ in range(4):
            bar.update(1)
    lines = buf.getvalue().splitlines()
    assert "\r" not in buf.getvalue()
    assert lines[0].startswith("upload:   0%") and lines[-1].startswith("upload: 100%") and "4/4" in lines[-1]


def test_study_callback_counts_units_done_including_an_earlier_run():
    buf = io.StringIO()
    progress, close = study_progress(stream=buf)
    progress(3, 10, "3 pairs from an earlier run")
    for done in range(4, 11):
        progress(done, 10, f"x1/y{done}: observable")
    close()
    last = buf.getvalue().splitlines()[-1]
    assert "10/10" in last and "x1/y10: observable" in last
