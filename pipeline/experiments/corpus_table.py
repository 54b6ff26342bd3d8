"""The robustness corpus's limits and its Markdown table (:mod:`pipeline.experiments.corpus`).

Issue 11's acceptance: a scene calibrates when the run succeeds (exit 0) and the final K is
within :data:`FOCAL_LIMIT_PERCENT` in focal length (the mean of the fx and fy errors) and
:data:`PP_LIMIT_PX` in principal point (:data:`PP_LIMIT_NEAR_CRITICAL_PX` on the near-critical
level walk-arounds); at least 19 of 20 scenes must.
"""

from __future__ import annotations

FOCAL_LIMIT_PERCENT = 0.5
PP_LIMIT_PX = 3.0
PP_LIMIT_NEAR_CRITICAL_PX = 10.0


def pp_limit(near_critical: bool) -> float:
    """The principal-point limit (px) of a scene."""
    return PP_LIMIT_NEAR_CRITICAL_PX if near_critical else PP_LIMIT_PX


def within_limits(row: dict) -> bool:
    """Whether a result row (:func:`pipeline.experiments.corpus.run_scene`) meets the limits."""
    if row.get("exit_code") != 0 or row.get("focal_error_percent") is None or row.get("pp_error_px") is None:
        return False
    return (row["focal_error_percent"] <= FOCAL_LIMIT_PERCENT
            and row["pp_error_px"] <= pp_limit(bool(row["near_critical"])))


def _f(v, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def _K(K) -> str:
    """``fx, fy, cx, cy`` of a (3, 3) K (nested lists) on one line."""
    return f"{K[0][0]:.1f}, {K[1][1]:.1f}, {K[0][2]:.1f}, {K[1][2]:.1f}"


def markdown_table(rows: list[dict]) -> str:
    """The result rows as a Markdown table, one line per scene, in scene order."""
    head = ("| scene | path | near-critical | K true (fx, fy, cx, cy) | size | views | axis spread (true) "
            "| exit | focal % | pp px | self-cal focal % | self-cal pp px | within limits | seconds |")
    lines = [head, "| " + " | ".join(["---"] * (head.count("|") - 1)) + " |"]
    for r in sorted(rows, key=lambda r: r["index"]):
        pp = _f(r.get("pp_error_px"), ".2f")
        if r.get("assumptions"):
            pp += " (assumed)"
        lines.append(
            f"| {r['scene']} | {r['path']} | {'yes' if r['near_critical'] else 'no'} | {_K(r['K_true'])} "
            f"| {r['image_size'][0]}x{r['image_size'][1]} | {r['n_views']} | {_f(r.get('axis_spread_true'), '.3f')} "
            f"| {r['exit_code']} | {_f(r.get('focal_error_percent'), '.3f')} | {pp} "
            f"| {_f(r.get('self_focal_error_percent'), '.3f')} | {_f(r.get('self_pp_error_px'), '.2f')} "
            f"| {'**pass**' if within_limits(r) else 'fail'} | {_f(r.get('seconds'), '.1f')} |")
    return "\n".join(lines) + "\n"


def pass_line(rows: list[dict]) -> str:
    """``"N of M within the limits (…)"``."""
    n = sum(within_limits(r) for r in rows)
    return (f"{n} of {len(rows)} within the limits (focal ≤ {FOCAL_LIMIT_PERCENT} %, principal point "
            f"≤ {PP_LIMIT_PX:g} px, ≤ {PP_LIMIT_NEAR_CRITICAL_PX:g} px on the near-critical walk-arounds)")


def failures(rows: list[dict]) -> str:
    """One line per failed run (exit code != 0): ``scene: exit N: message``; '' if none."""
    return "".join(f"- {r['scene']}: exit {r['exit_code']}: {r.get('error', '')}\n"
                   for r in sorted(rows, key=lambda r: r["index"]) if r.get("exit_code") != 0)


def corpus_markdown(rows: list[dict], meta: dict) -> str:
    """corpus.md: what was run, where and when, the table, the pass count and the failures."""
    out = [
        "# Robustness corpus\n",
        f"Command: `{meta.get('command', '')}`  ",
        f"Commit: {meta.get('commit') or 'unknown'}  ",
        f"Machine: {meta.get('machine', '')}  ",
        f"Date: {meta.get('date', '')}; wall time {_f(meta.get('wall_seconds'), '.0f')} s "
        f"(load average {_f(meta.get('load_average_start'), '.1f')} → {_f(meta.get('load_average_end'), '.1f')})\n",
        "Focal % is the mean of the fx and fy errors of the final K (after bundle adjustment), pp "
        "the principal-point error; self-cal the same of K_self_calibration; axis spread the second "
        "singular value of the true rotation axes (sfmcal.stratified.rotation_axis_spread). Seconds: "
        "wall time of the pipeline run (rendering excluded).\n",
        markdown_table(rows),
        f"**{pass_line(rows)}**\n",
    ]
    other = sorted({(r["scene"], r["commit"]) for r in rows if r.get("commit") and r["commit"] != meta.get("commit")})
    if other:
        out.append("Rows kept from runs at other commits: "
                   + ", ".join(f"{scene} ({commit[:10]})" for scene, commit in other) + "\n")
    fails = failures(rows)
    if fails:
        out += ["Failed runs:\n", fails]
    return "\n".join(out)
