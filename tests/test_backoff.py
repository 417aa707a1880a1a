"""edge.backoff: the retry delays every reconnecting part waits between attempts."""
import logging
import random

import pytest

from edge.backoff import Backoff

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


def test_backoff_doubles_to_a_ceiling_and_resets():
    b = Backoff(0.5, 3.0)
    assert [b.next_delay() for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    assert b.attempts == 5
    b.reset()
    assert b.attempts == 0
    assert b.next_delay() == 0.5


def test_a_first_delay_above_the_cap_is_kept_then_capped():
    b = Backoff(10.0, 5.0)
    assert [b.next_delay() for _ in range(3)] == [10.0, 5.0, 5.0]


def test_factor_other_than_two():
    b = Backoff(1.0, 100.0, factor=3.0)
    assert [b.next_delay() for _ in range(4)] == [1.0, 3.0, 9.0, 27.0]


def test_jitter_shortens_each_delay_within_its_fraction_and_keeps_the_cap():
    plain = Backoff(0.2, 1.0)
    jittered = Backoff(0.2, 1.0, jitter=0.5, rng=random.Random(7))
    base = [plain.next_delay() for _ in range(8)]
    got = [jittered.next_delay() for _ in range(8)]
    assert base == [0.2, 0.4, 0.8, 1.0, 1.0, 1.0, 1.0, 1.0]
    assert all(0.5 * b <= g <= b for b, g in zip(base, got))
    assert len(set(got[3:])) == 5  # at the cap the retries no longer come in step
    again = Backoff(0.2, 1.0, jitter=0.5, rng=random.Random(7))
    assert [again.next_delay() for _ in range(8)] == got


@pytest.mark.parametrize("kw, msg", [
    (dict(initial_s=0.0), "initial"), (dict(maximum_s=-1.0), "maximum"), (dict(factor=0.5), "factor"),
    (dict(jitter=1.0), "jitter"),
])
def test_bad_settings_are_errors(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Backoff(**kw)


def test_mavlink_endpoint_waits_the_backoff_and_resets_after_a_connect(monkeypatch):
    from edge.mavlink.link import Endpoint

    ep = Endpoint("tcp:127.0.0.1:9", retry_min_s=0.25, retry_max_s=1.0, log=logging.getLogger("t"))
    now = [100.0]
    monkeypatch.setattr("edge.mavlink.link.time.monotonic", lambda: now[0])
    waits = []
    for _ in range(5):
        ep._schedule_retry("down")
        waits.append(ep._next_try - now[0])
    assert waits == [0.25, 0.5, 1.0, 1.0, 1.0]
    monkeypatch.setattr(Endpoint, "_open", lambda self: object())
    ep._next_try = 0.0
    assert ep.connect()
    ep._conn = None
    ep._schedule_retry("down again")
    assert ep._next_try - now[0] == 0.25
