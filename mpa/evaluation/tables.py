"""Tables from episode metrics: per agent and split, each metric (x100 scale, as HUGSIM
reports) averaged over the split's scenes for every seed, then mean and std over seeds."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from mpa.evaluation.run import FORMAT, METRICS

SPLIT_TITLES = {
    "in_domain": "In-domain (Table 1)",
    "unseen": "Unseen nominal (Table 2, left)",
    "safety_critical": "Safety-critical (Table 2, right)",
}


def summarize(rows: list[dict]) -> dict:
    """{agent: {split: {metric: {mean, std, per_seed}, episodes}}}."""
    out: dict = {}
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["agent"], r["split"]), []).append(r)
    for (agent, split), rs in groups.items():
        seeds = sorted({r["seed"] for r in rs})
        entry = {"episodes": len(rs), "seeds": seeds}
        for m in METRICS:
            per_seed = [float(np.mean([r[m] for r in rs if r["seed"] == s])) for s in seeds]
            entry[m] = {"mean": float(np.mean(per_seed)), "std": float(np.std(per_seed)), "per_seed": per_seed}
        out.setdefault(agent, {})[split] = entry
    return out


def markdown(summary: dict, agents: list[str]) -> str:
    splits = [s for s in SPLIT_TITLES if any(s in summary.get(a, {}) for a in agents)]
    splits += sorted({s for a in agents for s in summary.get(a, {})} - set(splits))
    lines = []
    for split in splits:
        lines += [f"### {SPLIT_TITLES.get(split, split)}", ""]
        lines.append("| agent | " + " | ".join(m.upper() if m != "hdscore" else "HDScore" for m in METRICS) + " |")
        lines.append("|---" * (len(METRICS) + 1) + "|")
        for a in agents:
            e = summary.get(a, {}).get(split)
            if e is None:
                continue
            cells = [f"{e[m]['mean']:.1f} ± {e[m]['std']:.1f}" for m in METRICS]
            lines.append(f"| {a} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def csv_text(summary: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["agent", "split", "episodes"] + [f"{m}_{k}" for m in METRICS for k in ("mean", "std")])
    for agent, splits in summary.items():
        for split, e in splits.items():
            w.writerow([agent, split, e["episodes"]] + [f"{e[m][k]:.4f}" for m in METRICS for k in ("mean", "std")])
    return buf.getvalue()


def write_tables(out: Path, rows: list[dict], agents: list[str]) -> dict:
    from mpa.storage.atomic import write_text

    summary = summarize(rows)
    write_text(Path(out) / "summary.json", json.dumps({"format": FORMAT, "agents": summary}, indent=1))
    write_text(Path(out) / "tables.md", markdown(summary, agents))
    write_text(Path(out) / "tables.csv", csv_text(summary))
    from mpa.evaluation.figures import metric_bars

    metric_bars(summary, agents, Path(out) / "hdscore.png")
    return summary
