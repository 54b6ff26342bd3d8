"""The scaling study of issue 14 (item 4): sfmcal and pycolmap on rendered scenes of N views.

    sfmcal experiment scaling -o /tmp/scaling --views 10,20,40,80 --size 640x480
    sfmcal experiment scaling -o /tmp/scaling --views 160 --size 1024x768

For every N the scene (``pipeline.sample_scene``, seed 0: the sample box seen from N views) is
rendered into ``OUT/scene_N_WxH`` unless it is there already. Then ``sfmcal run`` (default
options, ``--mesh none``) and pycolmap's default pipeline (:func:`pipeline.peer.run_peer`, 2
threads) each run in a child process, one after the other, timed by this process with
``os.wait4``: wall seconds, user + system CPU seconds (the worker processes a child waited for
included) and the child's peak resident memory. sfmcal's seconds per stage are read from its
``calibration.json``. A finished measurement is kept in ``OUT/run_N_WxH/measure.json`` and not
repeated (delete it to measure again).

The table (``OUT/scaling.md``) gives each run and, per stage and image size, the exponent ``b`` of
``t = a N^b`` fitted by least squares on log t against log N over the runs from 20 views on (issue 14 asks for
no more than 1.3 from 20 to 160 views); ``OUT/scaling.png`` is the log-log plot. Wall seconds on a
loaded machine measure the other jobs too: the 1-minute load average before and after each run
is recorded beside it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pipeline.ground_truth_errors import frobenius_error

STAGES = ("features", "matching", "two_view", "projective", "calibrate", "metric")
FIT_FROM_VIEWS = 20


@dataclass
class Measure:
    """One child process: wall, cpu (user + system, waited-for children included) seconds, peak
    resident memory in bytes, exit code, 1-minute load average before and after."""

    wall: float
    cpu: float
    peak_rss: int
    exit_code: int
    load_before: float
    load_after: float


def _load() -> float:
    return float(os.getloadavg()[0])


def measure(argv: list[str], cwd: Path | None = None) -> Measure:
    """Run ``argv`` as a child process and measure it (its output goes to ours)."""
    load0, t0 = _load(), time.perf_counter()
    proc = subprocess.Popen(argv, cwd=cwd)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    return Measure(wall, usage.ru_utime + usage.ru_stime, int(usage.ru_maxrss) * 1024, proc.returncode,
                   load0, _load())


def _scene(out: Path, views: int, size: str) -> Path:
    """The rendered scene folder (rendered now if absent)."""
    scene = out / f"scene_{views}_{size}"
    if not (scene / "ground_truth.json").is_file():
        subprocess.run([sys.executable, "-m", "pipeline.sample_scene", "-o", str(scene), "--views", str(views),
                        "--size", size, "-q"], check=True)
    return scene


_PEER = ("import json, sys; from pipeline.peer import run_peer; r = run_peer(sys.argv[1], sys.argv[2], "
         "'default', 2); json.dump({'K': r.K.tolist(), 'registered': r.registered, 'total': r.total, "
         "'timings': r.timings}, open(sys.argv[3], 'w'))")


def run_one(out: Path, views: int, size: str) -> dict:
    """Measure sfmcal and pycolmap on the scene of ``views`` views of ``size`` ("WxH"); -> the
    record written to ``OUT/run_N_WxH/measure.json``."""
    folder = out / f"run_{views}_{size}"
    record_path = folder / "measure.json"
    if record_path.is_file():
        return json.loads(record_path.read_text())
    scene = _scene(out, views, size)
    folder.mkdir(parents=True, exist_ok=True)
    truth = np.asarray(json.loads((scene / "ground_truth.json").read_text())["K"], float)
    sf = measure([sys.executable, "-m", "pipeline.cli", "run", str(scene), "-o", str(folder / "sfmcal"), "-q",
                  "--mesh", "none", "--overwrite"])
    record = {"views": views, "size": size, "sfmcal": asdict(sf)}
    cal = folder / "sfmcal" / "calibration.json"
    if sf.exit_code == 0 and cal.is_file():
        doc = json.loads(cal.read_text())
        record["sfmcal"].update(stages=doc.get("seconds", {}),
                                frobenius=frobenius_error(np.asarray(doc["K"], float), truth),
                                frobenius_self=frobenius_error(np.asarray(doc["K_self_calibration"], float), truth))
    peer_json = folder / "pycolmap.json"
    pc = measure([sys.executable, "-c", _PEER, str(scene), str(folder / "pycolmap"), str(peer_json)])
    record["pycolmap"] = asdict(pc)
    if pc.exit_code == 0 and peer_json.is_file():
        peer = json.loads(peer_json.read_text())
        record["pycolmap"].update(stages=peer["timings"], registered=peer["registered"],
                                  frobenius=frobenius_error(np.asarray(peer["K"], float), truth))
    record_path.write_text(json.dumps(record, indent=1))
    return record


def exponent(views: np.ndarray, seconds: np.ndarray) -> float:
    """b of ``seconds = a views^b`` by least squares in log-log over the runs of at least
    ``FIT_FROM_VIEWS`` views (NaN with fewer than two)."""
    views, seconds = np.asarray(views, float), np.asarray(seconds, float)
    keep = (views >= FIT_FROM_VIEWS) & np.isfinite(seconds) & (seconds > 0)
    if keep.sum() < 2:
        return float("nan")
    return float(np.polyfit(np.log(views[keep]), np.log(seconds[keep]), 1)[0])


def _series(records: list[dict]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: (views, seconds)} for every stage, sfmcal's wall and CPU, pycolmap's wall and CPU."""
    ok = [r for r in records if r["sfmcal"]["exit_code"] == 0 and "stages" in r["sfmcal"]]
    v = np.array([r["views"] for r in ok], float)
    out = {s: (v, np.array([r["sfmcal"]["stages"].get(s, np.nan) for r in ok], float)) for s in STAGES}
    out["sfmcal wall"] = (v, np.array([r["sfmcal"]["wall"] for r in ok]))
    out["sfmcal CPU"] = (v, np.array([r["sfmcal"]["cpu"] for r in ok]))
    peer = [r for r in records if r["pycolmap"]["exit_code"] == 0]
    vp = np.array([r["views"] for r in peer], float)
    out["pycolmap wall"] = (vp, np.array([r["pycolmap"]["wall"] for r in peer]))
    out["pycolmap CPU"] = (vp, np.array([r["pycolmap"]["cpu"] for r in peer]))
    return out


def table(records: list[dict]) -> str:
    """Markdown: one row per run, then the fitted exponents."""
    lines = ["| views | size | sfmcal wall s / CPU s | peak RSS GB | " + " / ".join(STAGES) + " s | "
             "Frobenius K (K_self) | pycolmap wall s / CPU s | pycolmap peak GB | pycolmap Frobenius | load |",
             "|" + "---|" * 10]
    for r in sorted(records, key=lambda r: (r["views"], r["size"])):
        s, p = r["sfmcal"], r["pycolmap"]
        stages = " / ".join(f"{s['stages'].get(k, float('nan')):.1f}" for k in STAGES) if "stages" in s else \
            f"exit {s['exit_code']}"
        frob = f"{s['frobenius']:.1e} ({s['frobenius_self']:.1e})" if "frobenius" in s else "–"
        pfrob = f"{p['frobenius']:.1e}" if "frobenius" in p else f"exit {p['exit_code']}"
        lines.append(f"| {r['views']} | {r['size']} | {s['wall']:.1f} / {s['cpu']:.1f} | {s['peak_rss'] / 1e9:.2f} | "
                     f"{stages} | {frob} | {p['wall']:.1f} / {p['cpu']:.1f} | {p['peak_rss'] / 1e9:.2f} | {pfrob} | "
                     f"{s['load_before']:.1f} → {p['load_after']:.1f} |")
    for size in sorted({r["size"] for r in records}):
        fits = {name: exponent(*xy) for name, xy in _series([r for r in records if r["size"] == size]).items()}
        lines += ["", f"Exponent b of t = a N^b at {size} (least squares in log-log, runs of ≥ {FIT_FROM_VIEWS} "
                  "views; – with fewer than two):", "",
                  "| " + " | ".join(fits) + " |", "|" + "---|" * len(fits),
                  "| " + " | ".join("–" if not np.isfinite(b) else f"{b:.2f}" for b in fits.values()) + " |"]
    return "\n".join(lines) + "\n"


def plot(records: list[dict], path: Path) -> None:
    """The log-log plot of every series of :func:`_series` against the number of views."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    sizes = sorted({r["size"] for r in records})
    for size in sizes:
        for name, (v, t) in _series([r for r in records if r["size"] == size]).items():
            if len(v):
                style = "-o" if name in STAGES else ("--s" if name.startswith("sfmcal") else ":^")
                label = f"{name}{f' {size}' if len(sizes) > 1 else ''} (b {exponent(v, t):.2f})"
                ax.loglog(v, t, style, label=label, markersize=4)
    ax.set_xlabel("views")
    ax.set_ylabel("seconds")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("sfmcal and pycolmap on rendered scenes (b: fitted exponent from 20 views)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main(out: Path, views: list[int], size: str) -> str:
    """Measure every N of ``views`` at ``size``, then write OUT/scaling.md and OUT/scaling.png over
    every measurement kept in OUT (other sizes included); -> the table."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for n in views:
        run_one(out, n, size)
    records = [json.loads(p.read_text()) for p in sorted(out.glob("run_*/measure.json"))]
    text = table(records)
    (out / "scaling.md").write_text(text)
    plot(records, out / "scaling.png")
    return text
