"""The report of ``make generalize`` (``jaxplan.experiments.generalize``): ``summary.md`` (the
verdict against the target, what generalizes and what does not, what limited it, measured, and
the tables) and the labels and picks its figures share (``generalize_figures``). Everything
reads the assembled ``results.json`` document.
"""

from __future__ import annotations

import math

from jaxplan.report import format as fmt_
from jaxplan.report import plotting
from jaxplan.report.format import clock, percent

# --------------------------------------------------------------------------- labels and picks


def alg_color(alg: str) -> str:
    return plotting.COLORS.get(alg, "tab:purple")


def alg_label(alg: str) -> str:
    return plotting.LABELS.get(alg, alg)


def best_paper(entry: dict) -> tuple[str, dict] | None:
    paper = entry["baselines"].get("paper_fixed_map") or {}
    if not paper:
        return None
    alg = max(paper, key=lambda a: paper[a]["success"]["value"] or 0.0)
    return alg, paper[alg]


def with_baselines(entry: dict) -> list[tuple[str, dict, str, str]]:
    """(label, summary, color, marker) of every algorithm and baseline of one size."""
    rows = [(alg_label(a), s, alg_color(a), "o") for a, s in entry["algorithms"].items()]
    if "imitation" in entry["baselines"]:
        rows.append(
            (f"{alg_label('imitation')} (same network)", entry["baselines"]["imitation"], alg_color("imitation"), "D")
        )
    rw = entry["baselines"]["random_walk"]
    rows.append((f"random policy ({rw['env_limit']['max_steps']}-step limit)", rw["env_limit"], "0.5", "s"))
    rows.append((f"random policy ({rw['hw_limit']['max_steps']}-step limit)", rw["hw_limit"], "0.75", "s"))
    paper = best_paper(entry)
    if paper:
        rows.append((f"paper's fixed-map agent ({alg_label(paper[0])})", paper[1], "black", "x"))
    return rows


def _v(ci: dict | None) -> float:
    return math.nan if not ci or ci.get("value") is None else float(ci["value"])


def pct(ci: dict | None) -> str:
    """A rate's JSON interval in percent, ``96.9% [95.0, 98.0]`` (the value alone when the interval
    is a point or lacks a bound; ``n/a`` when missing)."""
    return fmt_.ci_text(ci, lambda x: percent(x, unit=""), unit="%", point_if_tight=True)


def _points(ci: dict | None) -> str:
    """A difference of rates in percentage points, signed, with its interval."""
    return fmt_.ci_text(ci, lambda x: percent(x, unit="", sign=True), point_if_tight=True)


def fmt_ci(ci: dict | None, digits: int = 2) -> str:
    """A JSON interval with ``digits`` decimals, ``1.05 [1.00, 1.10]`` (the value alone when the
    interval is a point or lacks a bound; ``n/a`` when missing)."""
    return fmt_.ci_text(ci, lambda x: fmt_.fixed(x, digits), point_if_tight=True)


# --------------------------------------------------------------------------- summary.md


def _verdict_lines(doc: dict) -> list[str]:
    t = doc["target"]
    lines = []
    target_entry = doc["sizes"].get(t["size"])
    head = (
        f"**Target** (held-out {t['size']} maps: the best algorithm reaches the goal on at least"
        f" {percent(t['success'], 0)} of maps with a mean path length within {t['length_ratio']}x of BFS): "
    )
    if not target_entry or "best" not in target_entry:
        lines.append(head + f"**not evaluated** in this run ({t['size']} not trained).")
    else:
        b = target_entry["best"]
        word = "**reached**" if b["meets_target"] else "**not reached**"
        lines.append(
            head + f"{word}. Best: {alg_label(b['algorithm'])}, success {pct(b['success'])}, mean path length"
            f" {fmt_ci(b['length_ratio'], 3)}x BFS over the maps it reaches (mean over seeds [95% bootstrap CI])."
        )
    lines.append("")
    gen, nogen = [], []
    for name, e in doc["sizes"].items():
        if "best" not in e:
            continue
        best = e["best"]["algorithm"]
        a = e["algorithms"][best]
        rw = e["baselines"]["random_walk"]["env_limit"]
        paper = best_paper(e)
        margin = _v(a["success"]) - _v(rw["success"])
        clear = a["success"]["lo"] is not None and a["success"]["lo"] > _v(rw["success"]) + 0.05
        text = (
            f"{name}: {alg_label(best)} reaches the goal on {pct(a['success'])} of {e['test_set']['maps']} held-out"
            f" maps (shortest path on {pct(a['optimal'])}; {fmt_ci(a['length_ratio'], 3)}x BFS when it arrives),"
            " against"
            f" {pct(rw['success'])} for a random policy with a {rw['max_steps']}-step limit"
        )
        if paper:
            text += f" and {pct(paper[1]['success'])} for the paper's fixed-map agent ({alg_label(paper[0])})"
        if clear:
            gen.append(text + f": {percent(margin, unit='', sign=True)} points over the random policy.")
        else:
            nogen.append(
                text + f": no clear margin over the random policy ({percent(margin, unit='', sign=True)} points)."
            )
        if paper:
            p = paper[1]
            nogen.append(
                f"{name}: the paper's fixed-map agent ({alg_label(paper[0])}, trained on {doc['baseline_map']} alone)"
                f" walks"
                f" its own map's shortest path for {percent(p['own_map_optimal'], 0)} of seeds but reaches the goal on"
                f" only {pct(p['success'])} of held-out maps: it observes only its own cell, so on a new map it"
                " replays the route of the map it learned (memorisation, not planning)."
            )
        bk = [r for r in a["buckets"] if r["maps"] >= 10]
        if len(bk) >= 2:
            nogen.append(
                f"{name}: success falls with path length: {pct(bk[0]['success'])} at BFS {bk[0]['bucket']},"
                f" {pct(bk[-1]['success'])} at BFS {bk[-1]['bucket']} ({bk[-1]['maps']} maps)."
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
        lines.append(f"- **{name}, {alg_label(best)}** ({a['total_steps']:,} env steps per seed):")
        lines.append(
            f"  - budget: validation success over the last 20% of training minus the 20% before:"
            f" {fmt_ci(trend, 3)}"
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
                f" (training split, BFS mean {fresh['bfs_mean']:.2f}) {pct(fresh['success'])}; on the held-out"
                f" maps (BFS mean {e['test_set']['bfs_mean']:.2f}) {pct(a['success'])}, a shift of"
                f" {fmt_ci(fresh['shift_vs_heldout'], 3)} from the split's reserved (start, goal) pairs."
            )
            if seen:
                gap = seen["gap_vs_fresh_train"]
                text += (
                    f" On {seen['maps_per_seed']} maps each seed did train on (its last map pool;"
                    f" {seen.get('coinciding_with_test', 0)} equal to a held-out map) {pct(seen['success'])}:"
                    f" {fmt_ci(gap, 3)} over fresh maps of the same distribution"
                )
                if gap["lo"] is not None and gap["lo"] > 0.03:
                    text += " - part of what it learned is memorised."
                    causes.append("memorisation")
                else:
                    text += " - no sign of memorising the maps it saw."
            lines.append(text)
            if _v(fresh["success"]) < doc["target"]["success"]:
                lines.append(
                    "    It falls short of the target on the training distribution itself, so the limit is learning"
                    " the task (network capacity / optimisation at this budget), not the transfer to new maps."
                )
                causes.append("capacity/optimisation")
        tr = d["training_episode_success_last"]
        lines.append(
            f"  - exploration: epsilon anneals 1 -> {d['epsilon_final']:.2f}"
            f" over {percent(doc['recipe']['eps_fraction'], 0)} of training; in the last 10% of rows, {pct(tr)} of the"
            " epsilon-greedy training episodes reached the goal;"
            f" {percent(d['fresh_maps_mean'] or 0, 0)} of episodes started on a map never used before"
            f" (min over rows {percent(d['fresh_maps_min'] or 0, 0)})."
        )
        if _v(tr) < _v(a["success"]) - 0.1:
            causes.append("exploration")
        hard = [r for r in a["buckets"] if r["maps"] >= 10]
        if hard and _v(hard[-1]["success"]) < 0.5:
            lines.append(
                f"  - horizon: maps with BFS {hard[-1]['bucket']} are solved {pct(hard[-1]['success'])} of the time:"
                " long paths are where it fails (sparse reward, credit assignment over many moves)."
            )
        lines.append("  - main limits here: " + (", ".join(dict.fromkeys(causes)) if causes else "none clear") + ".")
    return lines


def _table(e: dict) -> list[str]:
    head = ["agent", "success", "success per seed", "shortest path", "hazard hit", "path length / BFS (reached)"]
    head += ["success: fresh training-split maps", "success: maps trained on"]
    rows = []
    for alg, a in e["algorithms"].items():
        fresh = (a.get("fresh_train_maps") or {}).get("success")
        seen = (a.get("seen_maps") or {}).get("success")
        per_seed = ", ".join(percent(v, unit="") for v in a["per_seed"]["success"])
        rows.append([alg_label(alg), pct(a["success"]), per_seed, pct(a["optimal"]), pct(a["hazard"])])
        rows[-1] += [fmt_ci(a["length_ratio"], 3), pct(fresh), pct(seen)]
    na = fmt_.MISSING
    for label, summ, _, _ in with_baselines(e)[len(e["algorithms"]) :]:
        rows.append([label, pct(summ["success"]), "", pct(summ["optimal"]), pct(summ["hazard"])])
        rows[-1] += [fmt_ci(summ["length_ratio"], 3), na, na]
    for alg, p in (e["baselines"].get("paper_fixed_map") or {}).items():
        if best_paper(e) and alg == best_paper(e)[0]:
            continue
        rows.append([f"paper's fixed-map agent ({alg_label(alg)})", pct(p["success"]), "", pct(p["optimal"])])
        rows[-1] += [pct(p["hazard"]), fmt_ci(p["length_ratio"], 3), na, na]
    return fmt_.table_lines(head, rows)


def _kept_lines(e: dict) -> list[str]:
    """What ``keep_best`` changed: the kept policy's held-out success against the last row's."""
    lines = []
    for alg, a in e["algorithms"].items():
        k = a.get("kept_policy")
        if not k:
            continue
        last = ", ".join(percent(v, unit="") for v in k["last_row_per_seed"])
        steps = ", ".join(f"{v / 1000:g}k" for v in k["env_steps"])
        lines.append(
            f"- {alg_label(alg)}: kept the rows ending at {steps} env steps; the last row's policy would reach"
            f" {pct(k['last_row_success'])} (per seed {last}), the kept one {pct(a['success'])}"
            f" ({_points(k['gain'])} points per seed)."
        )
    if not lines:
        return []
    head = (
        "Policy kept (`keep_best`): each seed's network at its best metrics row by the validation maps'"
        " greedy success + optimal rate from the start + optimal rate from every free cell (later rows win"
        " ties), not at its last; the held-out maps played no part."
    )
    return [head, "", *lines, ""]


def _bucket_table(e: dict) -> list[str]:
    agents = with_baselines(e)
    if not agents:
        return []
    buckets = agents[0][1]["buckets"]
    rows = []
    for k, b in enumerate(buckets):
        cells = []
        for _, summ, _, _ in agents:
            r = summ["buckets"][k] if k < len(summ["buckets"]) else None
            cells.append(pct(r["success"]) if r else fmt_.MISSING)
        rows.append([b["bucket"], b["maps"], *cells])
    return fmt_.table_lines(["BFS length", "maps", *(label for label, *_ in agents)], rows)


# Published figures for planning networks on random grid maps, trained by imitation of shortest paths
# (supervised on expert actions, where ours learn from reward alone); their map generators, sizes
# and success definitions are their own, so they are anchors, not like-for-like comparisons.
ANCHORS = (
    ("value iteration network (Tamar et al., 2016)", "imitation of shortest paths", "8x8", "99.6% success"),
    ("gated path planning network (Lee et al., 2018)", "imitation of shortest paths", "15x15", "99.7% optimal"),
)


def _anchor_lines(doc: dict) -> list[str]:
    """The published anchors beside this run's best success per trained size."""
    rows = [list(anchor) for anchor in ANCHORS]
    for name, e in doc["sizes"].items():
        if "best" in e:
            b = e["best"]
            rows.append([f"this run: {alg_label(b['algorithm'])} ({doc['recipe']['network']})"])
            rows[-1] += ["reward alone (DQN family)", name]
            rows[-1].append(f"{pct(b['success'])} success, {pct(e['algorithms'][b['algorithm']]['optimal'])} optimal")
        if "imitation" in e["baselines"]:
            im = e["baselines"]["imitation"]
            rows.append([f"this run: {alg_label('imitation')} ({doc['recipe']['network']})"])
            rows[-1] += [
                "imitation of shortest paths",
                name,
                f"{pct(im['success'])} success, {pct(im['optimal'])} optimal",
            ]
    head = ["agent", "trained by", "map size", "reported"]
    return ["## Published anchors (another training regime)", "", *fmt_.table_lines(head, rows), ""]


def cell_count(size: str) -> int:
    """Cells of a size name ``"HxW"``."""
    return math.prod(map(int, size.split("x")))


def scored_sizes(doc: dict) -> list[str]:
    """Every held-out size some trained agent was scored on, smallest first."""
    sg = doc.get("size_generalization") or {}
    return sorted({n for by_alg in sg.values() for row in by_alg.values() for n in row}, key=cell_count)


def trained_label(doc: dict, size: str) -> str:
    """What agents of a trained size saw: ``"8x8"``, or with ``--mix-from 4x4`` ``"4x4..8x8 mix"``."""
    mix = doc["settings"].get("mix_from")
    return size if mix in (None, size) else f"{mix}..{size} mix"


def _size_generalization_lines(doc: dict) -> list[str]:
    """The success table of every trained agent on every held-out size (same parameters)."""
    sg = doc.get("size_generalization") or {}
    names = scored_sizes(doc)
    if len(names) < 2:
        return []
    walk = {n: (doc["sizes"].get(n) or doc["eval_sizes"][n])["baselines"]["random_walk"]["hw_limit"] for n in names}
    lines = [
        "## Size generalization",
        "",
        "Each trained agent, with the same parameters, on the held-out maps of every size (the network plans over"
        " whatever grid it is given, "
        + ("to the fixed point of its propagation" if "fixed_point" in doc["recipe"].get("plan", ()) else "H+W+4 steps")
        + "); **bold** where it trained. Cells: success % [95% CI over seeds]"
        " and, in brackets, the mean path length / BFS where reached. Sizes only scored, never trained on: "
        + (", ".join(doc.get("eval_sizes", {})) or "none")
        + ".",
        "",
    ]
    rows = []
    for size, by_alg in sg.items():
        for alg, row in by_alg.items():
            cells = []
            for n in names:
                r = row.get(n)
                text = fmt_.MISSING if r is None else f"{pct(r['success'])} ({fmt_ci(r['length_ratio'], 3)}x)"
                cells.append(f"**{text}**" if r and r["trained_on"] else text)
            rows.append([trained_label(doc, size), alg_label(alg), *cells])
    rows.append(["", "random walk (H*W moves)", *(pct(walk[n]["success"]) for n in names)])
    papers = {n: best_paper(doc["sizes"].get(n) or doc["eval_sizes"][n]) for n in names}
    if any(papers.values()):
        row = [pct(p[1]["success"]) + f" ({alg_label(p[0])})" if p else fmt_.MISSING for p in papers.values()]
        rows.append([doc["baseline_map"], "paper's fixed-map agent (its best)", *row])
    lines += fmt_.table_lines(["trained on", "algorithm", *names], rows)
    per_seed = [
        f"{trained_label(doc, size)} {alg} on {n}: " + ", ".join(percent(v) for v in r["per_seed_success"])
        for size, by_alg in sg.items()
        for alg, row in by_alg.items()
        for n, r in row.items()
        if not r["trained_on"]
    ]
    return [*lines, "", "Per seed (success): " + "; ".join(per_seed) + ".", "", *_length_lines(doc)]


def _length_lines(doc: dict) -> list[str]:
    """Success by BFS length from the start, every trained agent on every size it was scored on."""
    sg = doc.get("size_generalization") or {}
    labels: list[str] = []
    rows = []
    for size, by_alg in sg.items():
        for alg, row in by_alg.items():
            for n, r in row.items():  # smallest size first
                got = {b["bucket"]: b for b in r.get("by_length", [])}
                labels += [b for b in got if b not in labels]
                rows.append((trained_label(doc, size), alg_label(alg), n, got))
    table = [
        [t, a, n, *(f"{pct(g[b]['success'])} ({g[b]['maps']})" if b in g else fmt_.MISSING for b in labels)]
        for t, a, n, g in rows
    ]
    head = ["trained on", "agent", "held-out size", *(f"BFS {b}" for b in labels)]
    intro = "Success by BFS length from the start (maps in brackets; `by_length.png`):"
    return [intro, "", *fmt_.table_lines(head, table), ""] if labels else []


def summary_markdown(doc: dict) -> str:
    s = doc["settings"]
    t = doc.get("timing", {})
    lines = [
        "# Planning on maps never seen in training",
        "",
        f"`{doc['command'].strip()}`: {s['seeds']} seeds per algorithm and size, {s['test_maps']} held-out maps per"
        f" size, walls {s['walls']}, hazards {s['hazards']}"
        f"{' (--quick: a smoke run, not a result)' if s['quick'] else ''}."
        f" This invocation: {clock(t.get('wall_s', math.nan))} wall on {doc['provenance']['device']}"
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
        "- Training: every episode resets onto a fresh random reachable map drawn inside the compiled loop"
        + (
            " (`map='random-HxW'`, split 'train')"
            if s.get("mix_from") is None
            else f", of a random size from {s['mix_from']} up to the trained size at a random place in that"
            " frame, the rest walls (`map='random-hxw-HxW'`, split 'train')"
        )
        + f"; observation `grid` (wall, hazard, goal, agent planes) into a"
        f" `{doc['recipe']['network']}` Q-network, hidden {doc['recipe']['hidden']}"
        + (f" (plan options: {', '.join(doc['recipe']['plan'])})" if doc["recipe"].get("plan") else "")
        + f"; Adam lr {doc['recipe']['lr']}"
        + (
            f" (a cosine down to {doc['recipe']['lr_decay_to']:g}x of it over the run),"
            if doc["recipe"].get("lr_decay_to", 1.0) < 1.0
            else ","
        )
        + f" discount {doc['recipe']['discount']}, hard target copy every {doc['recipe']['target_env_steps']:,} env"
        f" steps, buffer {doc['recipe']['buffer_size']:,}, batch {doc['recipe']['batch_size']}, one update per"
        f" {', '.join(f'{v} env steps on {k}' for k, v in doc['recipe']['train_freq'].items())}; epsilon 1 ->"
        f" {doc['recipe']['eps_end']} over {percent(doc['recipe']['eps_fraction'], 0)} of training; wall bump reward"
        f" {doc['shaping']['reward_bump']} (the optimal policy is unchanged). Seeds are vmapped in one program"
        " (sharded over the CPU devices)."
        + (
            " The network scored is each seed's at its best metrics row on the trainer's validation maps"
            " (`keep_best`), not at its last."
            if doc["recipe"].get("keep_best")
            else ""
        )
        + " Why these settings: the RECIPE comment in"
        " jaxplan/experiments/generalize_setup.py (measured).",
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
            f" ({leak['distinct_train_maps']:,} distinct): {leak['coinciding_maps']} coincide with a held-out map"
            f" (of the trainer's {leak.get('validation_maps', 'n/a')} validation maps,"
            f" {leak.get('validation_coinciding', 'n/a')});"
            f" {percent(leak['test_pairs_reserved'], 0)} of held-out (start, goal) pairs are reserved for the test"
            " split,"
            f" {percent(leak['train_pairs_reserved'], 0)} of training pairs are.",
            "",
            *_table(e),
            "",
            *_kept_lines(e),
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
    lines += _size_generalization_lines(doc)
    lines += _anchor_lines(doc)
    lines += [
        "## Figures",
        "",
        "- `curves.png`: greedy success and shortest-path rate on the validation maps vs env steps.",
        "- `difficulty.png`: held-out success and path-length ratio by BFS length.",
        "- `heldout.png`: held-out success, shortest-path and hazard rates of every agent.",
        "- `gallery.png`: held-out maps with the planned greedy paths.",
        *(
            [
                "- `size_generalization.png`: held-out success against map size.",
                "- `by_length.png`: held-out success by BFS length, every size scored.",
            ]
            if "size_generalization.png" in doc.get("figures", [])
            else []
        ),
        "",
        "Per-seed, per-map results are in `cells/`; everything above is in `results.json`.",
        "",
    ]
    return "\n".join(lines)
