"""``cdpr-gateway demo``: its timeline and its scoring of what reached the PLC.

The full demo (three processes, a minute) is what ``make demo`` runs; the
loop it shows is tested end to end in tests/gateway/runtime/test_against_mock.py.
Here: the observer's own logic, on views shaped like the PLC's.
"""

from __future__ import annotations

import math

import numpy as np
from click.testing import CliRunner

from gateway.cli import main
from gateway.demo import _flags_per_sample, _Timeline, _View


def view(plc_s, *, seq=None, state=2, anomaly=False, safe=True, may=False, reason=5, hb=1):
    return _View(plc_s=plc_s, at_stop=True, stop_id=1, may_proceed=may, reason=reason,
                 heartbeat=hb, evaluated_seq=int(plc_s * 100) if seq is None else seq,
                 anomaly=anomaly, safe=safe and not anomaly, state=state,
                 relative_distance=math.nan if state == 1 else 0.5)


def test_flags_follow_the_verdicts_over_the_samples_they_cover():
    views = [view(1.0, state=1, safe=False), view(2.0), view(3.0, anomaly=True), view(4.0)]
    flags, covered = _flags_per_sample(views, 1000)
    assert covered == 401
    assert not flags[:201].any()  # calibrating, then safe up to seq 200
    assert flags[201:301].all()  # the anomaly verdict covers seq 201..300
    assert not flags[301:401].any()
    assert not flags[401:].any()  # never covered: not flagged


def test_the_timeline_prints_causes_before_effects_and_counts_flips(capsys):
    timeline = _Timeline([(10.0, 20.0)], settle_s=1.0)
    timeline.update(view(0.1, state=1, safe=False, reason=3))
    timeline.update(view(0.2, state=1, safe=False, reason=3))
    for t in np.arange(5.0, 8.0, 0.1):  # safe, gate waits, then releases
        timeline.update(view(t, may=t > 6.5, reason=0 if t > 6.5 else 5))
    for t in np.arange(10.5, 13.0, 0.1):  # anomaly with one brief flip back
        timeline.update(view(t, anomaly=not 10.7 < t < 10.9, reason=4))
    lines = capsys.readouterr().out.splitlines()
    text = "\n".join(lines)
    assert "FAN ON" in text
    anomaly = next(i for i, line in enumerate(lines) if "gateway: ANOMALY" in line)
    hold = next(i for i, line in enumerate(lines) if "reason ANOMALY" in line)
    assert anomaly < hold
    assert "after the fan came on" in lines[anomaly]
    assert "MAY PROCEED" in text
    assert "after 1 brief flip(s)" in lines[anomaly]


def test_demo_help_names_the_speed_option():
    result = CliRunner().invoke(main, ["demo", "--help"])
    assert result.exit_code == 0 and "--speed" in result.output


def test_the_demo_runs_a_copy_of_config_demo_toml_that_keeps_its_models_beside_it(tmp_path):
    from gateway.config import load_config
    from gateway.demo import _shipped_demo_config, _write_demo_config

    shipped = load_config(_shipped_demo_config())
    copy = load_config(_write_demo_config(tmp_path))
    assert copy.models.directory == (tmp_path / "models").resolve()
    assert shipped.models.directory != copy.models.directory
    # Only file locations may differ; the demo serves no secure endpoint, so no keys are used.
    where = {"models": True, "opcua": {"certificate", "private_key", "trusted_dir"}}
    assert shipped.opcua.security_policies == copy.opcua.security_policies == ()
    assert copy.model_dump(exclude=where) == shipped.model_dump(exclude=where)
