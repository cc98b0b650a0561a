"""Tests of ``teleop plot`` on real (synthetic) master and slave MCAP logs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from teleop import cli
from teleop.common.runtime.mcaplog import McapLog
from teleop.plot import PlotError, build_figure, load_log, plot_logs

MS = 1_000_000  # [ns]
N = 500  # steps of 10 ms: 5 s
WALL = 0.1  # [m]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _t(i: int) -> float:
    return i * 0.01


def _x_m(i: int) -> np.ndarray:
    """Master position: a ramp into the wall on axis 0, a sine on axis 1. Shape (2,)."""
    return np.array([min(0.15, 0.05 * _t(i)), 0.02 * np.sin(_t(i))])


def _write_master(path: Path, *, scheme: bool = True, metadata: bool = True) -> None:
    meta = {
        "scenario": {"name": "fig4.4", "toml": ""},
        "station": {"role": "master", "scheme": "tdp", "dof": "2"},
    }
    with McapLog(path, metadata=meta if metadata else {}, flush_interval_s=None) as log:
        log.add_topic("/master/state", {k: "array" for k in ("x_m", "v_m", "F_h", "F_fb", "x_ref")}
                      | {"t": "number"})
        log.add_topic("/watchdog", {"t": "number", "event": "string", "silence": "number"})
        if scheme:
            log.add_topic("/scheme", {"t": "number", "E_obs_m": "number", "E_diss_m": "number",
                                      "alpha": "number"})
        for i in range(N):
            x = _x_m(i)
            log.write("/master/state", i * 10 * MS, {
                "t": _t(i), "x_m": x, "v_m": np.zeros(2), "F_h": np.ones(2),
                "F_fb": np.array([-300.0 * max(0.0, x[0] - WALL), 0.0]), "x_ref": x,
            })
            if scheme:
                log.write("/scheme", i * 10 * MS, {"t": _t(i), "E_obs_m": 0.01 * i,
                                                   "E_diss_m": 0.002 * i, "alpha": 0.0})
        log.write("/watchdog", 250 * 10 * MS, {"t": 2.5, "event": "trip", "silence": 0.05})
        log.write("/watchdog", 260 * 10 * MS, {"t": 2.6, "event": "resume", "silence": 0.0})


def _write_slave(path: Path, *, scheme: bool = True, metadata: bool = True) -> None:
    meta = {"station": {"role": "slave", "scheme": "tdp", "dof": "2", "wall_x": str(WALL)}}
    with McapLog(path, metadata=meta if metadata else {}, flush_interval_s=None) as log:
        log.add_topic("/slave/state", {k: "array" for k in ("x_s", "v_s", "F_e", "x_ref")}
                      | {"t": "number", "contact": "boolean"})
        if scheme:
            log.add_topic("/scheme", {"t": "number", "E_obs_s": "number", "beta": "number"})
        for i in range(N):
            x_d = _x_m(max(0, i - 10))  # 100 ms delay
            x_s = np.minimum(x_d, [WALL + 0.001, 1.0])
            log.write("/slave/state", i * 10 * MS, {
                "t": _t(i), "x_s": x_s, "v_s": np.zeros(2),
                "F_e": np.array([600.0 * max(0.0, x_s[0] - WALL), 0.0]), "x_ref": x_d,
                "contact": bool(x_s[0] > WALL),
            })
            if scheme:
                log.write("/scheme", i * 10 * MS, {"t": _t(i), "E_obs_s": -0.01 * i, "beta": 1.0})


@pytest.fixture
def logs(tmp_path: Path) -> tuple[Path, Path]:
    master, slave = tmp_path / "master.mcap", tmp_path / "slave.mcap"
    _write_master(master)
    _write_slave(slave)
    return master, slave


def _lines(ax) -> dict[str, tuple[np.ndarray, np.ndarray]]:  # type: ignore[no-untyped-def]
    return {ln.get_label(): (np.asarray(ln.get_xdata()), np.asarray(ln.get_ydata()))
            for ln in ax.get_lines()}


def test_two_logs_give_a_png_with_position_force_energy_and_damping_panels(
    logs: tuple[Path, Path], tmp_path: Path
) -> None:
    out = plot_logs(list(logs), tmp_path / "figs" / "fig.png")
    assert out == tmp_path / "figs" / "fig.png"
    assert out.read_bytes()[:8] == PNG_MAGIC and out.stat().st_size > 10_000

    fig = build_figure([load_log(p) for p in logs])
    pos, force, energy, damping = fig.axes  # exactly four panels
    assert pos.get_ylabel() == "position [m]" and energy.get_ylabel() == "energy [J]"
    lines = _lines(pos)
    t, x_m = lines[r"master $x_m$"]
    np.testing.assert_allclose(t, [_t(i) for i in range(N)])
    np.testing.assert_allclose(x_m, [_x_m(i)[0] for i in range(N)])
    assert r"slave $x_s$" in lines and r"slave reference $k_p x_m^d$" in lines
    np.testing.assert_allclose(lines[f"wall {WALL:g} m"][1], [WALL, WALL])
    assert np.asarray(lines["watchdog trip (master)"][0]).tolist() == [2.5, 2.5]
    forces = _lines(force)
    assert forces[r"contact force $F_e$"][1].max() == pytest.approx(0.6)
    assert forces[r"feedback at master $F_{fb} = k_f F_e^d$"][1].min() == pytest.approx(-15.0)
    assert set(_lines(energy)) >= {"E_obs_m (master)", "E_diss_m (master)", "E_obs_s (slave)"}
    assert set(_lines(damping)) >= {"alpha (master)", "beta (slave)"}


def test_axis_and_time_window(logs: tuple[Path, Path]) -> None:
    loaded = [load_log(p) for p in logs]
    fig = build_figure(loaded, axis=1, tmin=1.0, tmax=2.0)
    t, x_m = _lines(fig.axes[0])[r"master $x_m$"]
    assert t.min() >= 1.0 and t.max() <= 2.0 and len(t) == 101
    np.testing.assert_allclose(x_m, [_x_m(i)[1] for i in range(100, 201)])
    assert not any(label.startswith("wall") for label in _lines(fig.axes[0]))  # wall on axis 0
    assert fig.axes[-1].get_xlim() == (1.0, 2.0)
    with pytest.raises(PlotError, match="--axis 2 out of range"):
        build_figure(loaded, axis=2)


def test_logs_without_scheme_or_metadata(tmp_path: Path) -> None:
    """Roles come from the topics when metadata is missing; no /scheme, two panels."""
    master, slave = tmp_path / "m.mcap", tmp_path / "s.mcap"
    _write_master(master, scheme=False, metadata=False)
    _write_slave(slave, scheme=False, metadata=False)
    loaded = [load_log(slave), load_log(master)]
    assert [log.role for log in loaded] == ["slave", "master"]
    fig = build_figure(loaded)
    assert len(fig.axes) == 2
    assert not any(label.startswith("wall") for label in _lines(fig.axes[0]))
    with pytest.raises(PlotError, match="a second master log"):
        build_figure([load_log(master), load_log(master)])


def test_cli_default_output_beside_the_first_log(
    logs: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    master, slave = logs
    assert cli.main(["plot", str(slave), str(master)]) == 0
    out = slave.parent / "plot.png"
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert capsys.readouterr().out.strip() == str(out)


def test_cli_errors_exit_2_with_one_message(
    logs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "nowhere" / "master.mcap"
    assert cli.main(["plot", str(logs[1]), str(missing)]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "no such file" in err and len(err.strip().splitlines()) == 1
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    assert cli.main(["plot", str(junk)]) == 2
    assert "junk.mcap" in capsys.readouterr().err
    assert cli.main(["plot", str(logs[0]), "--axis", "5"]) == 2
    assert "--axis 5" in capsys.readouterr().err
    assert not (tmp_path / "plot.png").exists()
