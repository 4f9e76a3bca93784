"""The trace of an episode's event: which event, and what was predicted before it."""

import numpy as np
import pytest

from observenet.eval.trace import event_time, main
from sim_pybullet.runner import Contact


def test_the_event_is_the_first_contact_else_the_first_three_second_standstill_after_two_seconds():
    t = np.round(np.arange(0, 20, 0.1), 1)
    v = np.full(t.shape, 8.0)
    v[:15] = 0.0  # standing at the start does not count: the first 2 s are left out
    assert event_time(t, v, []) == (pytest.approx(19.9), "end")
    v[80:105] = 0.1  # 2.5 s below 0.2 m/s: not yet a standstill
    v[120:] = 0.0  # from 12 s to the end
    assert event_time(t, v, []) == (pytest.approx(12.0), "standstill")
    contact = Contact(t_s=9.3, body_id=3, name="passer", kind="vehicle", x_m=0.0, y_m=0.0)
    assert event_time(t, v, [contact]) == (9.3, "collision")


def test_an_unknown_scenario_or_driver_is_named(capsys):
    with pytest.raises(SystemExit):
        main(["--scenario", "nowhere"])
    assert "--scenario 'nowhere' is unknown; choose from overtake" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--scenario", "overtake", "--driver", "nobody"])
    assert "--driver 'nobody' is unknown; choose from dwa" in capsys.readouterr().err
