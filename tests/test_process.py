"""``ctgym.process``: a recorded stop, and the second signal that ends at once."""

import os
import signal
import threading

import pytest

from ctgym.process import StopRequest, stop_on_signal


@pytest.mark.parametrize(
    ("signum", "second"),
    [(signal.SIGTERM, SystemExit), (signal.SIGINT, KeyboardInterrupt)],
    ids=["SIGTERM", "SIGINT"],
)
def test_the_first_signal_is_recorded_and_the_second_ends_at_once(signum, second):
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    with pytest.raises(second) as raised:
        with stop_on_signal() as stop:
            assert not stop.requested
            os.kill(os.getpid(), signum)
            assert stop.signum == signum and stop.exit_status == 128 + signum
            os.kill(os.getpid(), signum)
            pytest.fail("the second signal did not end the block")
    if second is SystemExit:
        assert raised.value.code == 143
    assert {s: signal.getsignal(s) for s in before} == before  # the handlers are given back


def test_outside_the_main_thread_nothing_is_installed():
    seen = {}

    def run():
        with stop_on_signal() as stop:
            seen["handler"] = signal.getsignal(signal.SIGTERM)
            seen["requested"] = stop.requested

    before = signal.getsignal(signal.SIGTERM)
    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    assert seen == {"handler": before, "requested": False}
    with pytest.raises(ValueError, match="no stop was requested"):
        _ = StopRequest().exit_status
