"""``summary.md`` of ``make generalize`` (``jaxplan.generalize``): the verdict against the
target, what generalizes and what does not, what limited it (measured), and the tables."""

from __future__ import annotations

import math

from jaxplan.generalize import (
    BASELINE_MAP,
    EPS_FRACTION,
    TARGET_SUCCESS,
    _best_paper,
    _clock,
    _fmt,
    _label,
    _pct,
    _v,
    _with_baselines,
)


def _verdict_lines(doc: dict) -> list[str]:
    t = doc["target"]
    lines = []
    target_entry = doc["sizes"].get(t["size"])
    head = (
        f"**Target** (held-out {t['size']} maps: the best algorithm reaches the goal on at least"
        f" {100 * t['success']:.0f}% of maps with a mean path length within {t['length_ratio']}x of BFS): "
    )
    if not target_entry or "best" not in target_entry:
        lines.append(head + f"**not evaluated** in this run ({t['size']} not trained).")
    else:
        b = target_entry["best"]
        word = "**reached**" if b["meets_target"] else "**not reached**"
        lines.append(
            head + f"{word}. Best: {_label(b['algorithm'])}, success {_pct(b['success'])}, mean path length"
            f" {_fmt(b['length_ratio'], 3)}x BFS over the maps it reaches (mean over seeds [95% bootstrap CI])."
        )
    lines.append("")
    gen, nogen = [], []
    for name, e in doc["sizes"].items():
        if "best" not in e:
            continue
        best = e["best"]["algorithm"]
        a = e["algorithms"][best]
        rw = e["baselines"]["random_walk"]["env_limit"]
        paper = _best_paper(e)
        margin = _v(a["success"]) - _v(rw["success"])
        clear = a["success"]["lo"] is not None and a["success"]["lo"] > _v(rw["success"]) + 0.05
        text = (
            f"{name}: {_label(best)} reaches the goal on {_pct(a['success'])} of {e['test_set']['maps']} held-out"
            f" maps (shortest path on {_pct(a['optimal'])}; {_fmt(a['length_ratio'], 3)}x BFS when it arrives), against"
            f" {_pct(rw['success'])} for a random policy with a {rw['max_steps']}-step limit"
        )
        if paper:
            text += f" and {_pct(paper[1]['success'])} for the paper's fixed-map agent ({_label(paper[0])})"
        if clear:
            gen.append(text + f": {100 * margin:+.1f} points over the random policy.")
        else:
            nogen.append(text + f": no clear margin over the random policy ({100 * margin:+.1f} points).")
        if paper:
            p = paper[1]
            nogen.append(
                f"{name}: the paper's fixed-map agent ({_label(paper[0])}, trained on {BASELINE_MAP} alone) walks"
                f" its own map's shortest path for {100 * p['own_map_optimal']:.0f}% of seeds but reaches the goal on"
                f" only {_pct(p['success'])} of held-out maps: it observes only its own cell, so on a new map it"
                " replays the route of the map it learned (memorisation, not planning)."
            )
        bk = [r for r in a["buckets"] if r["maps"] >= 10]
        if len(bk) >= 2:
            nogen.append(
                f"{name}: success falls with path length: {_pct(bk[0]['success'])} at BFS {bk[0]['bucket']},"
                f" {_pct(bk[-1]['success'])} at BFS {bk[-1]['bucket']} ({bk[-1]['maps']} maps)."
            )
    lines.append("**What generalizes.** " + (" ".join(gen) if gen else "Nothing clearly beats a random policy here."))
    lines.append("")
    lines.append("**What does not.** " + (" ".join(nogen) if nogen else "-"))
    return lines


def _limits_lines(doc: dict) -> list[str]:
    lines = []
    for name, e in doc["sizes"].items():
        if "best" not in e:
            continue
        best = e["best"]["algorithm"]
        a = e["algorithms"][best]
        d = a["diagnostics"]
        trend = d["validation_success_trend"]
        rising = trend["lo"] is not None and trend["lo"] > 0.0
        seen, fresh = a.get("seen_maps"), a.get("fresh_train_maps")
        causes = []
        lines.append(f"- **{name}, {_label(best)}** ({a['total_steps']:,} env steps per seed):")
        lines.append(
            f"  - budget: validation success over the last 20% of training minus the 20% before:"
            f" {_fmt(trend, 3)}"
            + (
                " - still rising, so more steps would help."
                if rising
                else " - no clear rise: at this recipe more steps of the same would help little."
            )
        )
        if rising:
            causes.append("budget")
        if fresh:
            text = (
                f"  - fit vs generalisation: success on {fresh['maps']} fresh maps of the training distribution"
                f" (training split, BFS mean {fresh['bfs_mean']:.2f}) {_pct(fresh['success'])}; on the held-out"
                f" maps (BFS mean {e['test_set']['bfs_mean']:.2f}) {_pct(a['success'])}, a shift of"
                f" {_fmt(fresh['shift_vs_heldout'], 3)} from the split's reserved (start, goal) pairs."
            )
            if seen:
                gap = seen["gap_vs_fresh_train"]
                text += (
                    f" On {seen['maps_per_seed']} maps each seed did train on (its last map pool;"
                    f" {seen.get('coinciding_with_test', 0)} equal to a held-out map) {_pct(seen['success'])}:"
                    f" {_fmt(gap, 3)} over fresh maps of the same distribution"
                )
                if gap["lo"] is not None and gap["lo"] > 0.03:
                    text += " - part of what it learned is memorised."
                    causes.append("memorisation")
                else:
                    text += " - no sign of memorising the maps it saw."
            lines.append(text)
            if _v(fresh["success"]) < TARGET_SUCCESS:
                lines.append(
                    "    It falls short of the target on the training distribution itself, so the limit is learning"
                    " the task (network capacity / optimisation at this budget), not the transfer to new maps."
                )
                causes.append("capacity/optimisation")
        tr = d["training_episode_success_last"]
        lines.append(
            f"  - exploration: epsilon anneals 1 -> {d['epsilon_final']:.2f}"
            f" over {100 * EPS_FRACTION:.0f}% of training; in the last 10% of rows, {_pct(tr)} of the"
            " epsilon-greedy training episodes reached the goal;"
            f" {100 * (d['fresh_maps_mean'] or 0):.0f}% of episodes started on a map never used before"
            f" (min over rows {100 * (d['fresh_maps_min'] or 0):.0f}%)."
        )
        if _v(tr) < _v(a["success"]) - 0.1:
            causes.append("exploration")
        hard = [r for r in a["buckets"] if r["maps"] >= 10]
        if hard and _v(hard[-1]["success"]) < 0.5:
            lines.append(
                f"  - horizon: maps with BFS {hard[-1]['bucket']} are solved {_pct(hard[-1]['success'])} of the time:"
                " long paths are where it fails (sparse reward, credit assignment over many moves)."
            )
        lines.append("  - main limits here: " + (", ".join(dict.fromkeys(causes)) if causes else "none clear") + ".")
    return lines


def _table(e: dict) -> list[str]:
    rows = [
        "| agent | success | shortest path | hazard hit | path length / BFS (reached) | success: fresh training-split"
        " maps | success: maps trained on |",
        "|---|---|---|---|---|---|---|",
    ]
    for alg, a in e["algorithms"].items():
        fresh = (a.get("fresh_train_maps") or {}).get("success")
        seen = (a.get("seen_maps") or {}).get("success")
        rows.append(
            f"| {_label(alg)} | {_pct(a['success'])} | {_pct(a['optimal'])} | {_pct(a['hazard'])} |"
            f" {_fmt(a['length_ratio'], 3)} | {_pct(fresh)} | {_pct(seen)} |"
        )
    for label, summ, _, _ in _with_baselines(e)[len(e["algorithms"]) :]:
        rows.append(
            f"| {label} | {_pct(summ['success'])} | {_pct(summ['optimal'])} | {_pct(summ['hazard'])} |"
            f" {_fmt(summ['length_ratio'], 3)} | n/a | n/a |"
        )
    for alg, p in (e["baselines"].get("paper_fixed_map") or {}).items():
        if _best_paper(e) and alg == _best_paper(e)[0]:
            continue
        rows.append(
            f"| paper's fixed-map agent ({_label(alg)}) | {_pct(p['success'])} | {_pct(p['optimal'])} |"
            f" {_pct(p['hazard'])} | {_fmt(p['length_ratio'], 3)} | n/a | n/a |"
        )
    return rows


def _bucket_table(e: dict) -> list[str]:
    agents = _with_baselines(e)
    if not agents:
        return []
    buckets = agents[0][1]["buckets"]
    rows = [
        "| BFS length | maps | " + " | ".join(label for label, *_ in agents) + " |",
        "|---|---|" + "---|" * len(agents),
    ]
    for k, b in enumerate(buckets):
        cells = []
        for _, summ, _, _ in agents:
            r = summ["buckets"][k] if k < len(summ["buckets"]) else None
            cells.append(_pct(r["success"]) if r else "n/a")
        rows.append(f"| {b['bucket']} | {b['maps']} | " + " | ".join(cells) + " |")
    return rows


def summary_markdown(doc: dict) -> str:
    s = doc["settings"]
    t = doc.get("timing", {})
    lines = [
        "# Planning on maps never seen in training",
        "",
        f"`{doc['command'].strip()}`: {s['seeds']} seeds per algorithm and size, {s['test_maps']} held-out maps per"
        f" size, walls {s['walls']}, hazards {s['hazards']}"
        f"{' (--quick: a smoke run, not a result)' if s['quick'] else ''}."
        f" This invocation: {_clock(t.get('wall_s', math.nan))} wall on {doc['provenance']['device']}"
        f" ({t.get('trained_cells', '?')} cells trained, {t.get('skipped_cells', '?')} loaded from cells/).",
        "",
        "## Verdict",
        "",
        *_verdict_lines(doc),
        "",
        "## What limited it (measured)",
        "",
        *_limits_lines(doc),
        "",
        "## Setup",
        "",
        f"- Training: every episode resets onto a fresh random reachable map drawn inside the compiled loop"
        f" (`map='random-HxW'`, split 'train'); observation `grid` (wall, hazard, goal, agent planes) into a"
        f" `{doc['recipe']['network']}` Q-network, hidden {doc['recipe']['hidden']}; Adam lr {doc['recipe']['lr']},"
        f" discount {doc['recipe']['discount']}, hard target copy every {doc['recipe']['target_env_steps']:,} env"
        f" steps, buffer {doc['recipe']['buffer_size']:,}, batch {doc['recipe']['batch_size']}, one update per"
        f" {', '.join(f'{v} env steps on {k}' for k, v in doc['recipe']['train_freq'].items())}; epsilon 1 ->"
        f" {doc['recipe']['eps_end']} over {100 * doc['recipe']['eps_fraction']:.0f}% of training; wall bump reward"
        f" {doc['shaping']['reward_bump']} (the optimal policy is unchanged). Seeds are vmapped in one program"
        " (sharded over the CPU devices). Why these settings: the RECIPE comment in jaxplan/generalize.py"
        " (measured).",
        "- Scoring: the greedy walk from each map's start (at most H*W moves); success = reaches the goal; shortest"
        " path = in the BFS number of moves; path length / BFS over the maps reached. Per seed the rate over maps;"
        f" then mean over seeds with a 95% percentile-bootstrap interval ({doc['n_boot']} resamples).",
        "- Baselines: a uniform random policy from the start (8 walks per map; with the env's time limit and with the"
        " greedy walk's H*W limit) and the paper's fixed-map agent (trained on paper-5x5 alone, `preset(alg,"
        " 'default')`, its own one-hot"
        " observation), scored on the same held-out maps.",
        "",
    ]
    for name, e in doc["sizes"].items():
        ts, leak = e["test_set"], e["leak_check"]
        lines += [
            f"## {name}",
            "",
            f"Held-out set: {ts['maps']} maps ({ts['distinct']} distinct) from split 'test', key {ts['seed']},"
            f" BFS length mean {ts['bfs_mean']:.2f}, max {ts['bfs_max']}; files {', '.join(ts['files'])}."
            f" Leak check: {leak['train_maps_drawn']:,} maps drawn from the trainer's own training generator"
            f" ({leak['distinct_train_maps']:,} distinct): {leak['coinciding_maps']} coincide with a held-out map;"
            f" {100 * leak['test_pairs_reserved']:.0f}% of held-out (start, goal) pairs are reserved for the test"
            " split,"
            f" {100 * leak['train_pairs_reserved']:.0f}% of training pairs are.",
            "",
            *_table(e),
            "",
            "Success by difficulty (BFS length from the start):",
            "",
            *_bucket_table(e),
            "",
        ]
        if e["algorithms"]:
            lines.append(
                "Training runs: "
                + "; ".join(
                    f"{alg} {a['total_steps']:,} steps x {s['seeds']} seeds in {a['timing']['train_s']:.0f} s"
                    for alg, a in e["algorithms"].items()
                )
                + "."
            )
            lines.append("")
    lines += [
        "## Figures",
        "",
        "- `curves.png`: greedy success and shortest-path rate on the validation maps vs env steps.",
        "- `difficulty.png`: held-out success and path-length ratio by BFS length.",
        "- `heldout.png`: held-out success, shortest-path and hazard rates of every agent.",
        "- `gallery.png`: held-out maps with the planned greedy paths.",
        "",
        "Per-seed, per-map results are in `cells/`; everything above is in `results.json`.",
        "",
    ]
    return "\n".join(lines)
