"""edge.progress: the one bar of every long job, redrawn on a terminal and plain lines elsewhere."""
import io

import pytest

from edge import progress
from edge.progress import LiveLine, Progress, format_duration, track

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


class Terminal(io.StringIO):
    def isatty(self):
        return True


@pytest.fixture
def clock(monkeypatch):
    now = [1000.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: now[0])
    return now


def test_format_duration():
    assert [format_duration(s) for s in (-3, 0, 59.9, 61, 3599, 3600, 3725)] == \
        ["00:00", "00:00", "00:59", "01:01", "59:59", "1:00:00", "1:02:05"]


def test_bar_text_counts_rate_and_time_left(clock):
    bar = Progress(10, label="sim generate", initial=2, stream=io.StringIO())
    clock[0] += 4.0
    bar.update(4)  # 4 frames in 4 s here; the 2 done before do not count towards the rate
    assert bar.text() == ("sim generate [##################............] 6/10  60.0%   1.0 frames/s "
                          "elapsed 00:04 ETA 00:04")
    bar.set_postfix(loss="0.412")
    assert bar.text().endswith("ETA 00:04 loss=0.412")


def test_without_a_total_it_counts_and_has_no_bar(clock):
    bar = Progress(None, label="eval", stream=io.StringIO())
    clock[0] += 2.0
    bar.update(5)
    assert bar.text() == "eval 5 frames   2.5 frames/s elapsed 00:02"


def test_on_a_terminal_the_line_is_redrawn_in_place_and_kept(clock):
    out = Terminal()
    bar = Progress(3, label="hha", stream=out)
    for _ in range(3):
        clock[0] += 1.0
        bar.update()
    bar.close()
    text = out.getvalue()
    assert text.count("\r\x1b[K") == 5  # the first draw, 3 updates (1 s apart > 0.5 s), the final one
    assert text.endswith("hha [" + "#" * 30 + "] 3/3 100.0%   1.0 frames/s elapsed 00:03 ETA 00:00\n")
    assert text.count("\n") == 1
    bar.update()
    assert out.getvalue() == text  # closed: nothing more


def test_elsewhere_a_plain_line_every_few_seconds(clock):
    out = io.StringIO()
    bar = Progress(100, stream=out, plain_interval_s=5.0)
    for _ in range(20):
        clock[0] += 1.0
        bar.update()
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert [line.split()[1] for line in lines] == ["0/100", "5/100", "10/100", "15/100", "20/100", "20/100"]


def test_leave_false_erases_the_bar_and_disabled_draws_nothing(clock):
    out = Terminal()
    bar = Progress(4, stream=out, leave=False)
    bar.update(4)
    bar.close()
    assert out.getvalue().endswith("\r\x1b[K") and "\n" not in out.getvalue()
    plain = io.StringIO()
    Progress(4, stream=plain, leave=False).close()
    assert plain.getvalue().count("\n") == 1  # the first line only
    quiet = Terminal()
    bar = Progress(4, stream=quiet, enabled=False)
    bar.update(4)
    bar.close()
    assert quiet.getvalue() == ""


def test_track_yields_every_item_and_closes_the_bar(clock):
    out = io.StringIO()
    assert list(track(range(7), label="ceiling", stream=out)) == list(range(7))
    assert out.getvalue().splitlines()[-1].startswith("ceiling [" + "#" * 30 + "] 7/7 100.0%")
    out = io.StringIO()
    for i in track(iter(range(100)), total=100, stream=out):
        if i == 2:
            break
    assert out.getvalue().splitlines()[-1].split()[1] == "2/100"


def test_live_line_redraws_and_ends_only_when_shown():
    out = Terminal()
    line = LiveLine(out)
    line.end()
    assert out.getvalue() == ""
    line.show("12 frames")
    line.show("13 frames")
    line.end()
    assert out.getvalue() == "\r\x1b[K12 frames\r\x1b[K13 frames\n"
    off = LiveLine(out, enabled=False)
    off.show("x")
    off.end()
    assert out.getvalue().endswith("13 frames\n")
