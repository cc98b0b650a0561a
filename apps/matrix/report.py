"""Outputs of ``teleop matrix``: results.csv, results.json, report.md, stability maps.

- ``results.csv``: one row per cell run: ``cell``, one column per axis (the value
  labels), the metric columns of :data:`teleop.matrix.cell.COLUMNS` and ``error``;
  booleans as ``true``/``false``, n/a as an empty field.
- ``results.json``: ``matrix`` (name, file, transport, axes, settings), ``missing``
  (skipped optional values and why), ``excluded`` (cells and reasons), ``cells``
  (the rows, with the traceback of failed cells; non-finite numbers as null),
  ``expectations`` (each with its violations), ``columns`` (definitions) and
  ``run`` (wall time, jobs, versions).
- ``report.md``: a short automatically generated reading (per scheme: fraction
  stable, how it splits along each axis, certified against measured stability,
  force fidelity of stable cells), the expectations, failed cells, *why* each
  cell that is not stable or violates an expectation failed (contact losses, force
  envelope, non-finite values, a hold window the run does not cover, watchdog
  trips, energy, hold fidelity), the maps, the table (packet counts with their
  denominators: delivered/sent, and dropped, superseded, rejected of each
  direction), the excluded cells and the column definitions. A cell whose
  ``stable`` is n/a is never counted stable.
- ``stability_map.png``: one panel per scheme, delay axis against environment axis
  (ordered by stiffness); each square is coloured by the fraction of its cells that
  are stable (over the other axes) and says ``k/n`` and the mean force fidelity of
  its stable cells. ``stability_map__AXIS-LABEL.png`` repeat it for each value of
  every other axis that has more than one.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from teleop.matrix.cell import COLUMNS
from teleop.matrix.spec import ExpectationResult, Matrix

__all__ = ["csv_columns", "failure_reasons", "plot_stability_maps", "reading", "write_csv", "write_json", "write_report"]


def csv_columns(matrix: Matrix) -> list[str]:
    """Column order of ``results.csv``."""
    return ["cell", *matrix.axes, *(c.name for c in COLUMNS), "error"]


def _csv_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> None:
    """Writes the rows as CSV (see the module docstring)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            w.writerow([_csv_value(r.get(c)) for c in columns])


def jsonable(x: Any) -> Any:
    """Plain JSON data: non-finite floats as None, tuples as lists, numpy scalars unwrapped."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path: Path, payload: Mapping[str, Any]) -> None:
    """Writes ``payload`` as indented JSON (strict: no NaN)."""
    path.write_text(json.dumps(jsonable(payload), indent=1, allow_nan=False) + "\n")


# ---------------------------------------------------------------------------------------
# The reading.

def _ok(rows: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    return [r for r in rows if r.get("status") == "ok"]


def _pct(k: int, n: int) -> str:
    return f"{k}/{n} ({100.0 * k / n:.0f} %)" if n else "0/0"


def _group_label(matrix: Matrix) -> str | None:
    return "scheme" if "scheme" in matrix.axes else None


def reading(matrix: Matrix, rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The automatic reading of the results, as markdown bullet lines."""
    lines: list[str] = []
    group = _group_label(matrix)
    groups = matrix.labels(group) if group else ["all cells"]
    others = [a for a in matrix.axes if a != group and len(matrix.axes[a]) > 1]
    by_group: dict[str, list[Mapping[str, Any]]] = {}
    for g in groups:
        sel = [r for r in rows if group is None or r.get(group) == g]
        if not sel:
            continue
        by_group[g] = sel
        ok = _ok(sel)
        failed = len(sel) - len(ok)
        stable = [r for r in ok if r["stable"] is True]
        text = f"- **{g}**: stable in {_pct(len(stable), len(ok))} of the cells run"
        if failed:
            text += f"; {failed} cell(s) failed to run"
        fid = [r["fidelity_hold"] for r in stable if _finite(r.get("fidelity_hold"))]
        n_na = sum(1 for r in ok if r.get("stable") is None)
        if n_na:
            text += f"; {n_na} cell(s) with no hold window (stable n/a, not counted stable)"
        if fid:
            text += f"; force fidelity of stable cells {np.mean(fid):.3f} (min {np.min(fid):.3f})"
        diss = [r["dissipation"] for r in ok if _finite(r.get("dissipation"))]
        if diss:
            text += f"; passivity controller dissipated {np.mean(diss):.3g} J on average"
        lines.append(text + ".")
        unstable = [r for r in ok if r["stable"] is not True]
        if unstable and stable:
            for a in others:
                parts = []
                split = True
                always_bad = []
                for lab in matrix.labels(a):
                    cell = [r for r in ok if r.get(a) == lab]
                    if not cell:
                        continue
                    k = sum(r["stable"] is True for r in cell)
                    parts.append(f"{lab} {k}/{len(cell)}")
                    if 0 < k < len(cell):
                        split = False
                    if k == 0:
                        always_bad.append(lab)
                text = f"  - by {a}: " + ", ".join(parts)
                if split and always_bad:
                    text += f" — unstable exactly when {a} is {', '.join(always_bad)}"
                lines.append(text)
        elif unstable:
            lines.append("  - unstable in every cell run.")
        cert = [r for r in ok if r.get("certified") is not None]
        if cert:
            c_bad = [r["cell"] for r in cert if r["certified"] and r["stable"] is not True]
            u_good = [r["cell"] for r in cert if not r["certified"] and r["stable"] is True]
            n_cert = sum(bool(r["certified"]) for r in cert)
            text = f"  - certified (start-up check) in {_pct(n_cert, len(cert))}"
            if c_bad:
                text += f"; certified but measured unstable: {len(c_bad)} ({_few(c_bad)})"
            if u_good:
                text += f"; not certified but measured stable: {len(u_good)} (the certificate is sufficient, not necessary)"
            lines.append(text + ".")
    if group and len(by_group) > 1:
        lines.extend(_pairwise(matrix, by_group))
    if matrix.missing_schemes:
        lines.append(f"- not run: scheme(s) {', '.join(matrix.missing_schemes)} (not in the registry yet).")
    return lines


def _pairwise(matrix: Matrix, by_group: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[str]:
    """Schemes compared on the same conditions (same labels on the other axes)."""
    others = [a for a in matrix.axes if a != "scheme"]
    index = {g: {tuple(r.get(a) for a in others): r for r in _ok(rs)} for g, rs in by_group.items()}
    names = list(index)
    out = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            common = set(index[a]) & set(index[b])
            if not common:
                continue
            a_only = sum(1 for k in common if index[a][k]["stable"] is True and index[b][k]["stable"] is not True)
            b_only = sum(1 for k in common if index[b][k]["stable"] is True and index[a][k]["stable"] is not True)
            out.append(f"- {a} vs {b} on the same {len(common)} conditions: {a} stable where {b} is not "
                       f"in {a_only}, the reverse in {b_only}.")
    return out


def _few(items: Sequence[str], n: int = 4) -> str:
    s = ", ".join(f"`{x}`" for x in items[:n])
    return s + (f" and {len(items) - n} more" if len(items) > n else "")


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


# ---------------------------------------------------------------------------------------
# report.md

def _md_num(x: Any, scale: float = 1.0, digits: int = 3) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        if not math.isfinite(x):
            return str(x)
        return f"{x * scale:.{digits}g}"
    return str(x)


_TABLE = (("stable", "stable", 1.0), ("certified", "certified", 1.0),
          ("max_contact_force", "max F [N]", 1.0), ("rms_contact_force", "RMS F [N]", 1.0),
          ("fidelity_hold", "fidelity", 1.0), ("free_motion_tracking_rms", "tracking [mm]", 1e3),
          ("drift", "drift [mm]", 1e3), ("dissipation", "dissip. [J]", 1.0),
          ("m2s", "m->s deliv./sent (drop, super., rej.)", 1.0),
          ("s2m", "s->m deliv./sent (drop, super., rej.)", 1.0),
          ("watchdog_trips", "wd trips", 1.0), ("deadline_misses", "misses", 1.0), ("wall_s", "wall [s]", 1.0))


def _packets(r: Mapping[str, Any], tag: str) -> str:
    """One direction's packet counts with their denominator: ``delivered/sent (dropped,
    superseded, rejected)``."""
    if r.get(f"sent_{tag}") is None:
        return "n/a"
    return (f"{r.get(f'delivered_{tag}')}/{r.get(f'sent_{tag}')} ({r.get(f'dropped_{tag}')}, "
            f"{r.get(f'superseded_{tag}')}, {r.get(f'rejected_{tag}')})")


def _table_value(r: Mapping[str, Any], key: str, scale: float) -> str:
    if key in ("m2s", "s2m"):
        return _packets(r, key)
    return _md_num(r.get(key), scale)


def failure_reasons(r: Mapping[str, Any]) -> list[str]:
    """Why a cell that ran is not stable, in the metrics' own terms (empty if stable):
    non-finite values, a hold window the run does not cover, contact losses, the
    force envelope against its limit; with the context that explains them
    (watchdog trips, negative energy (4.38), the hold fidelity)."""
    from teleop.common.analysis.metrics import ENVELOPE_LIMIT

    out: list[str] = []
    if r.get("finite") is False:
        out.append("non-finite positions or forces")
    if r.get("stable") is None and r.get("finite") is not False:
        out.append("no hold window (the run ends before the release starts, or no press script "
                   "against a wall): hold metrics n/a")
    losses = r.get("contact_losses")
    if isinstance(losses, int) and losses > 0:
        out.append(f"{losses} contact loss(es) in the hold window")
    env = r.get("force_envelope")
    if _finite(env) and env >= ENVELOPE_LIMIT or (isinstance(env, float) and math.isinf(env)):
        out.append(f"force envelope {_md_num(env)} >= {ENVELOPE_LIMIT} (mean F_e "
                   f"{_md_num(r.get('hold_force_mean'))} N, max {_md_num(r.get('max_contact_force'))} N)")
    if not out:
        return out
    trips = r.get("watchdog_trips")
    if isinstance(trips, int) and trips > 0:
        out.append(f"{trips} watchdog trip(s)")
    e_min = r.get("energy_min")
    if _finite(e_min) and e_min < 0.0:
        out.append(f"energy (4.38) down to {_md_num(e_min)} J: the channel generated energy")
    fid = r.get("fidelity_hold")
    if _finite(fid):
        out.append(f"hold fidelity {_md_num(fid)}")
    return out


def write_report(path: Path, matrix: Matrix, rows: Sequence[Mapping[str, Any]],
                 expectations: Sequence[ExpectationResult], run: Mapping[str, Any],
                 maps: Sequence[Path]) -> None:
    """Writes ``report.md`` (see the module docstring)."""
    ok = _ok(rows)
    failed = [r for r in rows if r.get("status") != "ok"]
    L: list[str] = [f"# Test matrix `{matrix.name}`", ""]
    if matrix.description:
        L += [matrix.description, ""]
    L += [f"- file: `{matrix.path}`",
          (f"- transport: {run['transport']}, {run['jobs']} worker(s), wall time {run['wall_s']:.1f} s "
           f"({60.0 * len(rows) / max(run['wall_s'], 1e-9):.1f} cells/min)"),
          (f"- cells: {len(rows)} run ({len(ok)} ok, {len(failed)} failed), "
           f"{len(matrix.excluded)} excluded, {len(_skipped_cells(matrix))} skipped"),
          (f"- every cell: {matrix.settings.get('duration', 'scenario')} s simulated, seed "
           f"{matrix.settings.get('seed', 'scenario')}, lockstep, allow_unstable = "
           f"{str(matrix.settings.get('allow_unstable')).lower()}"),
          "- axes: " + "; ".join(f"{a}: {', '.join(matrix.labels(a))}" for a in matrix.axes)]
    for value, why in matrix.skipped:
        L.append(f"- **missing**: {value.where} skipped: {why}")
    L += ["", "## Reading", "", *reading(matrix, rows), ""]
    if expectations:
        L += ["## Expectations", ""]
        for res in expectations:
            e = res.expectation
            why = f" — {e.reason}" if e.reason else ""
            if res.checked == 0:
                L.append(f"- {e.describe()}: not checked (no cell ran){why}")
            elif res.ok:
                L.append(f"- {e.describe()}: **met** in {res.checked} cell(s){why}")
            else:
                L.append(f"- {e.describe()}: **VIOLATED** in {len(res.violations)} of {res.checked} "
                         f"cell(s){why}")
                for cell, msgs in res.violations[:20]:
                    L.append(f"  - `{cell}`: {'; '.join(msgs)}")
                if len(res.violations) > 20:
                    L.append(f"  - and {len(res.violations) - 20} more (results.json)")
        L.append("")
    if failed:
        L += ["## Failed cells", ""]
        for r in failed:
            L.append(f"- `{r['cell']}` ({r['status']}): {r.get('error', '')}")
        L += ["", "Tracebacks: `results.json`, key `cells[].traceback`.", ""]
    violated: dict[str, list[str]] = {}
    for res in expectations:
        for cell, msgs in res.violations:
            violated.setdefault(cell, []).extend(msgs)
    why = [(r["cell"], failure_reasons(r), violated.get(r["cell"], [])) for r in ok]
    why = [w for w in why if w[1] or w[2]]
    if why:
        L += ["## Why cells failed", "",
              "Each cell that is not stable or violates an expectation, with the measured reasons.", ""]
        for cell, reasons, viol in why:
            parts = reasons + [f"expectation: {m}" for m in viol if m not in reasons]
            L.append(f"- `{cell}`: " + "; ".join(parts))
        L.append("")
    if maps:
        L += ["## Stability maps", ""]
        L += [f"![{m.stem}]({m.name})" for m in maps] + [""]
    L += ["## Results", ""]
    head = ["cell", *matrix.axes.keys(), *(t[1] for t in _TABLE)]
    L.append("| " + " | ".join(head) + " |")
    L.append("|" + "---|" * len(head))
    for r in rows:
        if r.get("status") != "ok":
            vals = [r["status"]] + [""] * (len(_TABLE) - 1)
        else:
            vals = [_table_value(r, k, s) for k, _, s in _TABLE]
        L.append("| " + " | ".join([f"`{r['cell']}`", *(str(r.get(a)) for a in matrix.axes), *vals]) + " |")
    L.append("")
    if matrix.excluded:
        L += ["## Excluded cells", ""]
        L += [f"- `{label}`: {reason}" for label, _, reason in matrix.excluded] + [""]
    L += ["## Columns", "", "| column | unit | definition |", "|---|---|---|"]
    L += [f"| {c.name} | {c.unit} | {c.doc} |" for c in COLUMNS]
    L += ["", ("Stable, force fidelity, tracking, drift and energy are defined in "
               "`teleop.common.analysis.metrics`; the cell columns in `teleop.matrix.cell`."), ""]
    path.write_text("\n".join(L))


def _skipped_cells(matrix: Matrix) -> list[str]:
    """Labels of the cells left out because an optional value was skipped."""
    import itertools

    names = list(matrix.axes)
    gone = {(v.axis, v.label) for v, _ in matrix.skipped}
    out = []
    for combo in itertools.product(*(matrix.axes[n] for n in names)):
        if any((v.axis, v.label) in gone for v in combo):
            out.append("__".join(v.label for v in combo))
    return out


# ---------------------------------------------------------------------------------------
# Stability maps.

def _env_order(matrix: Matrix, rows: Sequence[Mapping[str, Any]]) -> list[str]:
    labels = matrix.labels("env")
    ke: dict[str, float] = {}
    for lab in labels:
        vals = [r["Ke"] for r in rows if r.get("env") == lab and _finite(r.get("Ke"))]
        ke[lab] = float(np.mean(vals)) if vals else math.inf
    return sorted(labels, key=lambda lab: (ke[lab], labels.index(lab)))


def _map_figure(matrix: Matrix, rows: Sequence[Mapping[str, Any]], title: str, out: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [g for g in matrix.labels("scheme") if any(r.get("scheme") == g for r in rows)] \
        if "scheme" in matrix.axes else [None]
    if not panels:
        return None
    xs = matrix.labels("delay") if "delay" in matrix.axes else [None]
    ys = _env_order(matrix, rows) if "env" in matrix.axes else [None]
    w = max(4.0, 1.1 * len(xs) + 1.5)
    h = max(3.0, 0.75 * len(ys) + 1.6)
    fig, axs = plt.subplots(1, len(panels), figsize=(w * len(panels), h), squeeze=False)
    cmap = plt.get_cmap("RdYlGn")
    for ax, g in zip(axs[0], panels, strict=True):
        grid = np.full((len(ys), len(xs)), np.nan)
        for iy, y in enumerate(ys):
            for ix, x in enumerate(xs):
                sel = [r for r in rows if (g is None or r.get("scheme") == g)
                       and (x is None or r.get("delay") == x) and (y is None or r.get("env") == y)]
                ok = _ok(sel)
                failed = len(sel) - len(ok)
                if not sel:
                    ax.text(ix, iy, "—", ha="center", va="center", fontsize=8, color="0.5")
                    continue
                stable = [r for r in ok if r["stable"] is True]
                if ok:
                    grid[iy, ix] = len(stable) / len(ok)
                fid = [r["fidelity_hold"] for r in stable if _finite(r.get("fidelity_hold"))]
                text = f"{len(stable)}/{len(ok)}"
                if fid:
                    text += f"\nK_f {np.mean(fid):.2f}"
                if failed:
                    text += f"\n{failed} failed"
                ax.text(ix, iy, text, ha="center", va="center", fontsize=7)
        ax.imshow(grid, cmap=cmap, vmin=0.0, vmax=1.0, aspect="auto", origin="lower")
        ax.set_xticks(range(len(xs)), [str(x or "base") for x in xs], rotation=30, ha="right", fontsize=8)
        ax.set_yticks(range(len(ys)), [str(y or "base") for y in ys], fontsize=8)
        ax.set_xlabel("delay")
        ax.set_ylabel("environment (by stiffness)")
        ax.set_title(str(g or "all cells"))
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_stability_maps(out_dir: Path, matrix: Matrix, rows: Sequence[Mapping[str, Any]]) -> list[Path]:
    """Draws the stability maps (see the module docstring); returns the files written."""
    if not rows:
        return []
    done = []
    p = _map_figure(matrix, rows, f"{matrix.name}: fraction of cells stable (K_f: force fidelity of "
                    "stable cells)", out_dir / "stability_map.png")
    if p is not None:
        done.append(p)
    for a in matrix.axes:
        if a in ("scheme", "delay", "env") or len(matrix.axes[a]) < 2:
            continue
        for lab in matrix.labels(a):
            sel = [r for r in rows if r.get(a) == lab]
            if not sel:
                continue
            p = _map_figure(matrix, sel, f"{matrix.name}, {a} = {lab}", out_dir / f"stability_map__{a}-{lab}.png")
            if p is not None:
                done.append(p)
    return done
