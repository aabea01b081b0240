"""The monitor's summary line (uwb_relpose.ros.monitor_node.summary_line)."""

import re

import numpy as np

import ros_helpers  # noqa: F401 (first: the network-safe env, and a skip without rclpy)

from uwb_relpose.ros.monitor_node import summary_line  # noqa: I100


def _figures(line: str) -> dict:
    values = re.findall(r'(?:RMSE position|CRLB|rotation|mean NEES) ([0-9.]+|n/a)', line)
    assert len(values) == 5, line
    return dict(zip(('pos', 'crlb_pos', 'rot', 'crlb_rot', 'nees'), values))


def test_summary_is_the_rms_of_the_rows():
    rng = np.random.default_rng(3)
    rows = np.abs(rng.normal(0.2, 0.05, size=(50, 5)))
    f = _figures(summary_line('summary', rows, 50, 50))
    for key, col in (('pos', 0), ('crlb_pos', 2), ('rot', 1), ('crlb_rot', 3)):
        assert f[key] == f'{np.sqrt(np.mean(rows[:, col] ** 2)):.3f}'
    assert f['nees'] == f'{rows[:, 4].mean():.2f}'
    assert 'left out' not in summary_line('summary', rows, 50, 50)


def test_a_declared_unknown_direction_is_left_out_of_the_crlb_but_not_of_the_errors():
    rng = np.random.default_rng(4)
    rows = np.abs(rng.normal(0.2, 0.05, size=(40, 5)))
    wide = rows.copy()
    wide[0, 3] = 1e3              # sqrt(trace) of a declared 1e6 rotation variance: 1,000 rad
    wide[1, 2] = 1.7e3            # and of a declared position
    line = summary_line('summary', wide, 40, 40)
    f = _figures(line)
    rest = wide[2:]
    assert f['crlb_pos'] == f'{np.sqrt(np.mean(rest[:, 2] ** 2)):.3f}'
    assert f['crlb_rot'] == f'{np.sqrt(np.mean(rest[:, 3] ** 2)):.3f}'
    assert f['rot'] == f'{np.sqrt(np.mean(wide[:, 1] ** 2)):.3f}'     # every pose's error
    assert '2 pose(s) declaring a direction unknown left out of the CRLB' in line
    # Every pose declared: no bound to print, and no NaN either.
    every = wide.copy()
    every[:, 3] = 1e3
    assert _figures(summary_line('summary', every, 40, 40))['crlb_rot'] == 'n/a'
