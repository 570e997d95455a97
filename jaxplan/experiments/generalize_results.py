"""results.json of ``make generalize``: the held-out sets' descriptions and leak checks, the random
policy's scores, every cell's held-out scores with intervals over seeds, size generalization and
the verdict against the target (``assemble``)."""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np

from jaxplan.config import PLAN_OPTIONS
from jaxplan.env.mapset import MapSet
from jaxplan.experiments import heldout
from jaxplan.experiments.generalize_setup import (
    BASELINE_MAP,
    EPS_FRACTION,
    RECIPE,
    SCHEMA,
    SHAPING,
    TARGET_ENV_STEPS,
    TARGET_RATIO,
    TARGET_SIZE,
    TARGET_SUCCESS,
    TRAINED_KINDS,
    Settings,
    max_steps_for,
    size_name,
    train_freq_for,
    training_config,
    training_distribution,
)
from jaxplan.experiments.heldout import ci, summarize
from jaxplan.experiments.runner import provenance
from jaxplan.training import evaluation


def _rw_summaries(ts: MapSet, max_steps: int, seed: int) -> dict:
    maps = ts.params()
    out = {}
    for tag, limit in (("env_limit", max_steps), ("hw_limit", ts.shape[0] * ts.shape[1])):
        w = evaluation.random_walks(maps, heldout.RANDOM_WALKS, limit, seed)
        out[tag] = {
            "max_steps": int(limit),
            "walks_per_map": heldout.RANDOM_WALKS,
            **summarize(w["success"], w["hazard"], w["length"], ts.bfs),
        }
    return out


def _slope(curve: list[list[float | None]], frac: float = 0.2) -> dict:
    """Per seed: mean over the last ``frac`` of rows minus the mean over the ``frac`` before."""
    x = np.array([[np.nan if v is None else v for v in row] for row in curve], np.float64)
    t = x.shape[1]
    k = max(1, int(round(t * frac)))
    if t < 2 * k:
        return ci(np.full(x.shape[0], np.nan))
    return ci(np.nanmean(x[:, -k:], 1) - np.nanmean(x[:, -2 * k : -k], 1))


def _test_set_entry(name: str, ts: MapSet, settings: Settings) -> dict:
    """A held-out set's description, its leak check against the training stream of its size (the
    reserved (start, goal) pairs keep them apart whether or not anyone trains on that size) and
    the random policy on it."""
    cfg = training_config(settings.algorithms[0], ts.shape, settings)
    return {
        "test_set": {
            "maps": int(ts.cells.shape[0]),
            "distinct": len(set(ts.map_keys())),
            "seed": ts.info["seed"],
            "fingerprint": ts.fingerprint,
            "files": [f"test_maps/{name}.npz", f"test_maps/{name}.txt"],
            "bfs_mean": float(ts.bfs.mean()),
            "bfs_max": int(ts.bfs.max()),
            "bfs_histogram": np.bincount(ts.bfs).tolist(),
            "gallery": heldout.gallery_indices(ts.bfs),
        },
        "leak_check": heldout.leak_check(cfg, training_distribution(cfg), ts),
        "baselines": {"random_walk": _rw_summaries(ts, max_steps_for(ts.shape), settings.seed)},
    }


def size_generalization(cells, results, cross, test_sets, seed: int) -> dict:
    """Per training size, per algorithm, per held-out size (its own included): success, optimal
    rate and path length ratio with 95% intervals over seeds, and the per-seed success."""
    out: dict[str, dict] = {}
    for cell in cells:
        data = results.get(cell.hash)
        if cell.kind not in TRAINED_KINDS or data is None:
            continue
        walks = {cell.size: data["evaluation"][cell.size]}
        walks.update({j.on: d["evaluation"] for j, d in cross.items() if j.cell is cell})
        row = {}
        for name in sorted(walks, key=lambda n: test_sets[n].shape[0] * test_sets[n].shape[1]):
            summ = summarize(*heldout.decode(walks[name]), test_sets[name].bfs, seed, heldout.LONG_BUCKETS)
            row[name] = {
                "trained_on": name == cell.size,
                **{k: summ[k] for k in ("success", "optimal", "length_ratio", "hazard")},
                "per_seed_success": summ["per_seed"]["success"],
                "by_length": [{k: b[k] for k in ("bucket", "lo", "hi", "maps", "success")} for b in summ["buckets"]],
            }
        out.setdefault(cell.size, {})[cell.algorithm] = row
    return out


def applied_plan(settings: Settings) -> list[str]:
    """The mvprop options the run's training configs have on (none for other networks)."""
    cfg = training_config(settings.algorithms[0], settings.sizes[0], settings)
    return [module for field, module in PLAN_OPTIONS.items() if getattr(cfg, field)]


def _paper_entry(data: dict, walks: dict, ts: MapSet, seed: int) -> dict:
    """The fixed-map agent's entry for held-out maps of one size (``walks``: its encoded
    evaluation there): the held-out summary and its success and optimality on its own map."""
    return {
        **summarize(*heldout.decode(walks), ts.bfs, seed),
        "own_map_success": float(np.mean(data["own_map"]["success"])),
        "own_map_optimal": float(np.mean(data["own_map"]["optimal"])),
    }


def assemble(settings, cells, results, test_sets, stale, devices, cross) -> dict:
    """results.json's content from the cells' results, the size-generalization scores (``cross``:
    ``{CrossScore: its results}``) and the baselines."""
    doc: dict[str, Any] = {
        "schema": SCHEMA,
        "command": "python experiments/generalize.py " + " ".join(sys.argv[1:]) if sys.argv else "",
        "settings": settings.to_dict(),
        "recipe": {
            **{k: (list(v) if isinstance(v, tuple) else v) for k, v in RECIPE.items()},
            "network": settings.network,
            "hidden": list(settings.hidden),
            "lr": settings.lr,
            "lr_decay_to": settings.lr_decay_to,
            "keep_best": settings.keep_best,
            "plan": applied_plan(settings),
            "train_freq": {size_name(sh): train_freq_for(sh) for sh in settings.sizes},
            "target_env_steps": TARGET_ENV_STEPS,
            "eps_fraction": EPS_FRACTION,
        },
        "shaping": SHAPING,
        "target": {"size": size_name(TARGET_SIZE), "success": TARGET_SUCCESS, "length_ratio": TARGET_RATIO},
        "baseline_map": BASELINE_MAP,
        "n_boot": heldout.N_BOOT,
        "level": 0.95,
        "stale_cell_files": stale,
        "sizes": {},
        "provenance": provenance(devices),
    }
    trained_sizes = {size_name(shape) for shape in settings.sizes}
    doc["eval_sizes"] = {
        name: _test_set_entry(name, ts, settings) for name, ts in test_sets.items() if name not in trained_sizes
    }
    doc["size_generalization"] = size_generalization(cells, results, cross, test_sets, settings.seed)
    for cell in cells:  # the fixed-map agent on held-out maps of its size, when only scored there
        data = results.get(cell.hash)
        if cell.kind != "paper" or data is None:
            continue
        for name, walks in data["evaluation"].items():
            if name in doc["eval_sizes"]:
                entry = doc["eval_sizes"][name]["baselines"].setdefault("paper_fixed_map", {})
                entry[cell.algorithm] = _paper_entry(data, walks, test_sets[name], settings.seed)
    for name, ts in test_sets.items():
        if name not in trained_sizes:
            continue
        entry: dict[str, Any] = {
            **_test_set_entry(name, ts, settings),
            "config": {alg: training_config(alg, ts.shape, settings).to_dict() for alg in settings.algorithms},
            "algorithms": {},
        }
        for cell in cells:
            data = results.get(cell.hash)
            if data is None:
                continue
            if cell.kind == "random" and cell.size == name:
                s, h, length = heldout.decode(data["evaluation"][name])
                summ = summarize(s, h, length, ts.bfs, settings.seed)
                held = np.asarray(summ["per_seed"]["success"], np.float64)
                seen, fresh_tr = data.get("seen", {}), data.get("fresh_train")
                other: dict[str, Any] = {}
                if seen.get("maps"):
                    r = heldout.per_seed_rates(*heldout.decode(seen), np.asarray(seen["bfs"]))
                    other["seen_maps"] = {
                        "maps_per_seed": seen["maps"],
                        "coinciding_with_test": seen.get("coinciding_with_test"),
                        "bfs_mean": float(np.mean(seen["bfs"])),
                        **{k: ci(v) for k, v in r.items()},
                    }
                if fresh_tr:
                    r = heldout.per_seed_rates(*heldout.decode(fresh_tr), np.asarray(fresh_tr["bfs"]))
                    other["fresh_train_maps"] = {
                        "maps": len(fresh_tr["bfs"]),
                        "bfs_mean": float(np.mean(fresh_tr["bfs"])),
                        **{k: ci(v) for k, v in r.items()},
                        "shift_vs_heldout": ci(r["success"] - held),
                    }
                    if seen.get("maps"):
                        seen_r = heldout.per_seed_rates(*heldout.decode(seen), np.asarray(seen["bfs"]))
                        other["seen_maps"]["gap_vs_fresh_train"] = ci(seen_r["success"] - r["success"])
                if "kept" in data:  # keep_best: each seed's best validation row, against its last
                    k = data["kept"]
                    last = heldout.decode(k["last_row"])[0].mean(axis=1)
                    other["kept_policy"] = {
                        "rule": "each seed's best metrics row by loop.row_score on the validation maps (ties: later)",
                        "env_steps": k["env_steps"],
                        "validation_score": k["score"],
                        "last_row_success": ci(last),
                        "last_row_per_seed": last.round(4).tolist(),
                        "gain": ci(held - last),
                    }
                curves = data["curves"]
                fresh = [v for row in curves["fresh_maps"] for v in row if v is not None]
                entry["algorithms"][cell.algorithm] = {
                    **summ,
                    **other,
                    "diagnostics": {
                        "validation_success_last": ci([row[-1] for row in curves["greedy_success"]]),
                        "validation_success_trend": _slope(curves["greedy_success"]),
                        "training_episode_success_last": ci(
                            [
                                np.nanmean([np.nan if v is None else v for v in row[-max(1, len(row) // 10) :]])
                                for row in curves["success_rate"]
                            ]
                        ),
                        "epsilon_final": curves["epsilon"][0][-1],
                        "fresh_maps_min": min(fresh) if fresh else None,
                        "fresh_maps_mean": float(np.mean(fresh)) if fresh else None,
                    },
                    "curves": {
                        "env_steps": curves["env_steps"],
                        "greedy_success": curves["greedy_success"],
                        "greedy_optimal": curves["greedy_optimal"],
                    },
                    "paths": data["evaluation"][name]["paths"],
                    "total_steps": cell.config.total_steps,
                    "timing": data["timing"],
                }
            elif cell.kind == "imitation" and cell.size == name:
                s, h, length = heldout.decode(data["evaluation"][name])
                entry["baselines"]["imitation"] = {
                    **summarize(s, h, length, ts.bfs, settings.seed),
                    "updates": cell.identity["updates"],
                    "maps_per_update": cell.identity["maps_per_update"],
                    "final_accuracy": ci([row[-1] for row in data["curves"]["accuracy"]]),
                    "paths": data["evaluation"][name]["paths"],
                    "timing": data["timing"],
                }
            elif cell.kind == "paper" and name in data["evaluation"]:
                walks = data["evaluation"][name]
                paper = {**_paper_entry(data, walks, ts, settings.seed), "paths": walks["paths"]}
                entry["baselines"].setdefault("paper_fixed_map", {})[cell.algorithm] = paper
        algs = entry["algorithms"]
        if algs:
            best = max(
                algs, key=lambda a: (algs[a]["success"]["value"] or 0.0, -(algs[a]["length_ratio"]["value"] or 9))
            )
            b = algs[best]
            entry["best"] = {
                "algorithm": best,
                "success": b["success"],
                "length_ratio": b["length_ratio"],
                "meets_target": bool(
                    (b["success"]["value"] or 0) >= TARGET_SUCCESS
                    and (b["length_ratio"]["value"] or math.inf) <= TARGET_RATIO
                ),
            }
        doc["sizes"][name] = entry
    target = doc["sizes"].get(size_name(TARGET_SIZE), {}).get("best")
    doc["target"]["reached"] = None if target is None else target["meets_target"]
    return doc
