"""``teleop sim``: files written, summary contents, unknown scenario."""

from __future__ import annotations

import json

from teleop.cli import main
from teleop.common.runtime.mcaplog import read_messages, read_metadata


def test_sim_writes_summary_plots_and_mcap(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["sim", "3.7.3-saturation", "--out", str(out), "--duration", "0.4"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"] == "3.7.3-saturation"
    assert set(summary["variants"]) == {"no-share", "share"}
    share = summary["variants"]["share"]
    assert share["metrics"]["tau_req_max"] <= 500.0 + 1e-3  # (3.68) already in the first 0.4 s
    assert "TorqueLimit" in share["controller"]
    # the thesis's claims beside the measured numbers
    claims = {(c["variant"], c["metric"]): c for c in summary["thesis"]}
    bound = claims[("share", "tau_req_max")]
    assert bound["thesis"] == 500.0 and bound["measured"] == share["metrics"]["tau_req_max"]
    assert "Fig. 3.10" in bound["thesis_says"]
    assert claims[("no-share", "tau_req_max")]["thesis"] is None  # qualitative
    for png in ("tasks.png", "errors.png", "joints.png", "torques.png", "sliding.png"):
        assert (out / png).stat().st_size > 10_000
    msgs = list(read_messages(out / "sim.mcap"))
    assert len(msgs) == 2 * 100  # one message per tick and variant
    assert {m.topic for m in msgs} == {"/sim/share/state", "/sim/no-share/state"}
    assert len(msgs[0].data["q"]) == 4
    assert "scenario" in read_metadata(out / "sim.mcap")
    assert "share" in capsys.readouterr().out


def test_sim_unknown_scenario_lists_known(capsys):
    assert main(["sim", "3.7.9-flying"]) == 2
    err = capsys.readouterr().err
    assert "3.7.1-regulation" in err and "3.7.4-delay" in err
