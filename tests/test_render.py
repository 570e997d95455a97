"""Rendering: the numpy frame builder, the greedy walk, the PNG (size, content, pixels where the
cells are), the GIF (one frame per time step), the ``jaxplan render`` entry point (exact
policies and a saved model through ``jaxplan.training.checkpoint.load_run``), and the Tk viewer run
headless under Xvfb (skipped when neither Xvfb nor a display is available).
"""

import os
import select
import shutil
import subprocess
import sys
import types
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import matplotlib.image as mpimg
import numpy as np
import pytest
from PIL import Image

from jaxplan import cli, planning
from jaxplan.env import constants as C
from jaxplan.env import get_map, make_env_params, make_params
from jaxplan.report import render, viewer

ROOT = Path(__file__).resolve().parents[1]
RED, BLACK, YELLOW, GREY = (np.array(c) for c in (render.AGENT_RED, (0, 0, 0), render.GOAL_YELLOW, render.WALL_GREY))


def close(pixel, rgb, tol=30) -> bool:
    """``pixel`` (uint8 RGB or float RGB[A] in [0, 1]) is within ``tol`` of ``rgb`` in every channel."""
    p = np.asarray(pixel, dtype=float)[:3]
    if p.max() <= 1.0 and np.asarray(pixel).dtype.kind == "f":
        p = p * 255
    return bool(np.all(np.abs(p - np.asarray(rgb, float)) <= tol))


@jax.jit
def _oracles(params):
    q = planning.value_iteration(params, 0.9).q
    walk = planning.greedy_rollout(q, params)
    sp = planning.shortest_path(params)
    return q, walk.path, walk.length, sp.positions, sp.length


@pytest.fixture(scope="module")
def oracles():
    """Per preset (one compile per shape): Q* (value iteration at the paper's discount), its
    greedy rollout (path, length) and a BFS shortest path (padded positions, length)."""
    out = {}
    for name in ("paper-5x5", "maze-10x10"):
        q, path, length, sp_pos, sp_len = jax.device_get(_oracles(make_params(name)))
        out[name] = types.SimpleNamespace(q=q, path=path, length=int(length), sp_pos=sp_pos, sp_len=int(sp_len))
    return out


# --------------------------------------------------------------------------- imports and layouts


def test_import_needs_no_display_tk_or_pyplot():
    code = (
        "import sys, jaxplan.report.render, jaxplan.report.viewer\n"
        "assert 'tkinter' not in sys.modules, 'tkinter imported'\n"
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


def test_as_layout_accepts_maps_params_names_and_ascii():
    grid_map = get_map("paper-5x5")
    from_params = render.as_layout(make_params("paper-5x5"))
    for obj in (grid_map, "paper-5x5", grid_map.to_ascii(), from_params):
        lay = render.as_layout(obj)
        assert np.array_equal(lay.cells, grid_map.cells)
        assert lay.start == grid_map.start and lay.goal == grid_map.goal
    batched = jax.tree.map(lambda x: jnp.stack([x, x]), make_params("paper-5x5"))
    with pytest.raises(ValueError, match="no batch axis"):
        render.as_layout(batched)
    with pytest.raises(TypeError):
        render.as_layout(3)


# --------------------------------------------------------------------------- greedy walk


def test_greedy_path_matches_planning_rollout(oracles):
    for name, o in oracles.items():
        walk = render.greedy_path(get_map(name), o.q)
        assert walk.outcome == "goal"
        assert walk.moves == o.length == o.sp_len
        assert np.array_equal(walk.positions, o.path[: walk.moves + 1])


def test_greedy_path_hazard_and_loop():
    lay = render.as_layout("paper-5x5")  # hazards at (1, 2) and (2, 1)
    table = np.full((5, 5), C.RIGHT)
    table[0, 2] = C.DOWN
    walk = render.greedy_path(lay, table)
    assert walk.outcome == "hazard" and walk.moves == 3
    assert walk.positions.tolist() == [[0, 0], [0, 1], [0, 2], [1, 2]]
    # all "up" from the start bumps the border: the walk stays, a cell repeats, it loops
    stuck = render.greedy_path(lay, np.full((5, 5), C.UP))
    assert stuck.outcome == "loop" and stuck.positions.tolist() == [[0, 0], [0, 0]]
    assert "loops" in stuck.describe()


def test_episode_positions_drops_padding(oracles):
    o = oracles["paper-5x5"]
    pos = render.episode_positions(o.sp_pos)
    assert len(pos) == o.sp_len + 1 == 7
    assert tuple(pos[-1]) == get_map("paper-5x5").goal
    # with ``length``, a bump (a repeated cell) inside the episode is kept
    assert len(render.episode_positions([[0, 0], [0, 0], [0, 1], [0, 1]], length=2)) == 3
    with pytest.raises(ValueError):
        render.episode_positions(np.zeros((0, 2)))


# --------------------------------------------------------------------------- numpy frames


def test_frame_builder_puts_agent_and_cells_where_they_are():
    lay = render.as_layout("maze-10x10")
    px = 20
    agent = (2, 4)
    trail = [(0, 0), (0, 1), (0, 2), (1, 2), (2, 2), (2, 3), agent]
    frame = render.frame_rgb(lay, agent, trail, cell_px=px)
    assert frame.dtype == np.uint8 and frame.shape == render.frame_shape(lay.cells.shape, px, progress=False)

    def at(pos):
        return frame[render.cell_center(pos, px)]

    assert close(at(agent), RED, 0)
    reds = np.all(frame == RED, axis=-1)
    rows, cols = np.nonzero(reds)
    assert rows.min() // px == rows.max() // px == agent[0] and cols.min() // px == cols.max() // px == agent[1]
    assert close(at(lay.start), render.TRAIL, 0)  # visited, agent gone
    assert close(at((4, 0)), render.WHITE, 0)  # empty, not visited
    assert close(at((3, 5)), BLACK, 0)  # hazard
    assert close(at((0, 3)), GREY, 0)  # wall
    assert close(at(lay.goal), YELLOW, 0)
    assert close(frame[0, 5], render.GRID_LINE, 0)
    # default agent: at the start; on the goal the yellow circle still shows around it
    assert close(render.frame_rgb(lay, cell_px=px)[render.cell_center(lay.start, px)], RED, 0)
    on_goal = render.frame_rgb(lay, lay.goal, cell_px=px)
    gr, gc = lay.goal
    block = on_goal[gr * px : (gr + 1) * px, gc * px : (gc + 1) * px]
    assert close(block[px // 2, px // 2], RED, 0) and np.all(block == YELLOW, axis=-1).sum() > px
    with pytest.raises(ValueError, match="off the"):
        render.frame_rgb(lay, (10, 0))


def test_frame_progress_strip():
    lay = render.as_layout("corridor-1x4")
    px = 24
    frame = render.frame_rgb(lay, (0, 1), cell_px=px, progress=(1, 4))
    assert frame.shape == render.frame_shape((1, 4), px)
    strip = frame[px:]
    filled = np.all(strip[0] == render.PROGRESS_FG, axis=-1).sum()
    assert filled == round(4 * px / 4)


# --------------------------------------------------------------------------- PNG


def test_png_is_a_real_image_with_cells_where_they_are(tmp_path, oracles):
    name, dpi = "paper-5x5", 80
    lay = render.as_layout(name)
    out = render.render_map_png(get_map(name), tmp_path / "map.png", q_table=oracles[name].q, dpi=dpi)
    img = mpimg.imread(out)
    assert img.shape[:2] == render.png_shape(lay.cells.shape, dpi)
    colours = np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 50  # heat map, arrows, text, colorbar: far from blank

    def at(pos):
        return img[render.png_cell_pixel(lay.cells.shape, pos, dpi)]

    for hazard in zip(*np.nonzero(lay.cells == C.HAZARD), strict=True):
        assert close(at(hazard), BLACK, 25), at(hazard)
    gr, gc = lay.goal
    assert close(at((gr - 0.25, gc)), YELLOW, 25)
    sr, sc = lay.start
    assert close(at((sr - 0.3, sc - 0.3)), RED, 40)  # a corner of the agent square
    # the heat map: V* = 1 next to the goal is darker than V* = 0.59 at (1, 1)
    near, far = at((2 - 0.3, 3 + 0.3))[:3].sum(), at((1 - 0.3, 1 + 0.3))[:3].sum()
    assert near < far - 0.5
    # the greedy path (orange) passes through (3, 0), a corner of the optimal walk
    assert close(at((3, 0)), render.PATH_ORANGE, 40)


def test_png_without_q_and_other_sizes(tmp_path, oracles):
    cases = [("maze-10x10", render.episode_positions(oracles["maze-10x10"].sp_pos)), ("rooms-16x16", None)]
    for name, positions in cases:
        out = render.render_map_png(name, tmp_path / f"{name}.png", path_positions=positions)
        img = mpimg.imread(out)
        assert img.shape[:2] == render.png_shape(get_map(name).shape)
        assert len(np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 5


def test_png_rejects_a_q_table_of_the_wrong_shape(tmp_path):
    with pytest.raises(ValueError, match=r"q_table: shape \(4, 4, 4\)"):
        render.render_map_png("paper-5x5", tmp_path / "x.png", q_table=np.zeros((4, 4, 4)))


# --------------------------------------------------------------------------- GIF


def gif_frames(path) -> list[np.ndarray]:
    with Image.open(path) as im:
        frames = []
        for i in range(im.n_frames):
            im.seek(i)
            frames.append(np.asarray(im.convert("RGB")))
    return frames


def test_gif_has_one_frame_per_step_with_the_agent_on_the_path(tmp_path, oracles):
    name, px = "paper-5x5", 16
    o = oracles[name]  # the shortest path's positions are padded to H*W + 1 rows
    out = render.render_episode_gif(make_params(name), o.sp_pos, tmp_path / "ep.gif", fps=10, cell_px=px)
    frames = gif_frames(out)
    assert len(frames) == o.sp_len + 1 == 7
    for frame, p in zip(frames, o.sp_pos[: o.sp_len + 1], strict=True):
        assert frame.shape == render.frame_shape((5, 5), px)
        assert close(frame[render.cell_center(p, px)], RED)
    with Image.open(out) as im:
        assert im.info.get("duration") == 100 and im.info.get("loop") == 0


def test_gif_keeps_frames_where_the_agent_bumps(tmp_path):
    # a bump leaves the agent in place: the progress strip still makes the frame distinct
    positions = [[0, 0], [0, 0], [0, 1], [0, 2], [0, 3]]
    out = render.render_episode_gif("corridor-1x4", positions, tmp_path / "bump.gif", cell_px=8, length=4)
    assert len(gif_frames(out)) == 5


# --------------------------------------------------------------------------- jaxplan render


def render_main(argv):
    return cli.main(["render", *argv])


def test_render_main_optimal_policy_writes_png_and_gif(tmp_path, capsys):
    png, gif = tmp_path / "out" / "p.png", tmp_path / "out" / "p.gif"
    assert render_main(["--map", "paper-5x5", "--policy", "optimal", "--out", str(png), "--gif", str(gif)]) == 0
    assert mpimg.imread(png).shape[:2] == render.png_shape((5, 5))
    assert len(gif_frames(gif)) == 7
    assert "7 frames" in capsys.readouterr().out
    assert render_main(["--map", "paper-5x5", "--policy", "shortest", "--gif", str(tmp_path / "s.gif")]) == 0
    assert len(gif_frames(tmp_path / "s.gif")) == 7  # the BFS path has 6 moves too
    assert render_main(["--map", "paper-5x5", "--policy", "none", "--out", str(tmp_path / "n.png")]) == 0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--map", "nope", "--out", "x.png"], "is not a preset"),
        (["--map", "paper-5x5"], "nothing to write"),
        (["--model", "somewhere", "--policy", "optimal", "--out", "x.png"], "only without --model"),
        (["--discount", "1.5", "--out", "x.png"], "discount"),
    ],
)
def test_render_main_errors_are_one_line(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert render_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and err.startswith("jaxplan: error:")


class FakeState(NamedTuple):
    """The fields of a batched ``TrainState`` that rendering reads."""

    params: Any
    env_params: Any
    env_steps: Any
    best: Any = None  # a ``state.Best`` with keep_best


def _fake_model(monkeypatch, seeds: int):
    """Make ``load_run`` return an untrained network of ``seeds`` seeds."""
    from jaxplan.env import observe
    from jaxplan.presets import preset
    from jaxplan.training import checkpoint, loop

    config = preset("dqn", "default", map="corridor-1x4", hidden=(8,))
    env_params = loop.default_env_params(config)
    obs = observe(config.obs_mode, env_params.start, env_params)
    params = [loop.parts(config).network.init(jax.random.key(k), obs) for k in range(seeds)]
    state = FakeState(
        params=jax.tree.map(lambda *xs: jnp.stack(xs), *params),
        env_params=jax.tree.map(lambda x: jnp.stack([x] * seeds), env_params),
        env_steps=jnp.zeros(seeds, jnp.int32),
    )
    monkeypatch.setattr(checkpoint, "load_run", lambda path: checkpoint.SavedRun(config, state, None, {}))
    return config, params, env_params


@pytest.mark.parametrize("seeds", [1, 2])
def test_render_main_from_a_saved_model(seeds, tmp_path, monkeypatch):
    from jaxplan.training import loop

    config, params, env_params = _fake_model(monkeypatch, seeds)
    index = seeds - 1
    scene = render.scene_for_model("model-dir", seed_index=index)
    expected = np.asarray(loop.q_values(config, params[index], env_params))
    np.testing.assert_allclose(scene.q_table, expected, rtol=1e-6)
    assert np.array_equal(scene.walk.positions, render.greedy_path(env_params, expected).positions)
    assert scene.layout.name == "corridor-1x4"
    png = tmp_path / "m.png"
    argv = ["--model", "model-dir", "--seed-index", str(index), "--out", str(png), "--gif", str(tmp_path / "m.gif")]
    assert render_main(argv) == 0
    assert mpimg.imread(png).shape[:2] == render.png_shape((1, 4))
    assert render_main(["--model", "model-dir", "--seed-index", "5", "--out", str(png)]) == 2
    assert render_main(["--model", "model-dir", "--map", "paper-5x5", "--out", str(png)]) == 2  # other shape


def test_render_shows_the_kept_network_of_a_keep_best_model(monkeypatch):
    from jaxplan.training import checkpoint, loop
    from jaxplan.training.state import Best

    config, params, env_params = _fake_model(monkeypatch, 2)
    state = checkpoint.load_run("model-dir").state
    swapped = jax.tree.map(lambda x: x[::-1], state.params)  # seed 0 kept seed 1's network
    kept = state._replace(best=Best(swapped, jnp.zeros(2), jnp.zeros(2, jnp.int32)))
    monkeypatch.setattr(checkpoint, "load_run", lambda path: checkpoint.SavedRun(config, kept, None, {}))
    scene = render.scene_for_model("model-dir", seed_index=0)
    expected = np.asarray(loop.q_values(config, params[1], env_params))
    np.testing.assert_allclose(scene.q_table, expected, rtol=1e-6)


def test_render_main_reports_a_bad_model_folder_in_one_line(capsys, tmp_path):
    assert render_main(["--model", str(tmp_path / "missing"), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--model:" in err and "is not a folder" in err


# --------------------------------------------------------------------------- Tk viewer


def _has_tkinter() -> bool:
    try:
        import tkinter  # noqa: F401
    except ImportError:
        return False
    return True


needs_tk = pytest.mark.skipif(not _has_tkinter(), reason="tkinter is not installed for this Python")


@pytest.fixture(scope="module")
def display():
    """A DISPLAY for Tk: a private Xvfb (it picks a free display number) if the binary exists,
    else the session's DISPLAY; skip when there is neither."""
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        if os.environ.get("DISPLAY"):
            yield os.environ["DISPLAY"]
            return
        pytest.skip("no DISPLAY and no Xvfb binary (install it: apt-get install -y xvfb)")
    proc = subprocess.Popen(
        [xvfb, "-displayfd", "1", "-screen", "0", "640x480x24", "-nolisten", "tcp"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 15)
        line = proc.stdout.readline().decode().strip() if ready else ""
        if not line.isdigit():
            pytest.skip(f"Xvfb did not start (it said {line!r})")
        yield f":{line}"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@needs_tk
def test_viewer_cli_runs_headless_under_xvfb(display):
    argv = ["-m", "jaxplan.cli", "view", "--map", "paper-5x5", "--frames", "4", "--delay-ms", "10"]
    env = dict(os.environ, DISPLAY=display)
    out = subprocess.run([sys.executable, *argv], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "showed 4 frames of paper-5x5" in out.stdout


@needs_tk
def test_viewer_shows_each_step_with_the_agent_on_it(display, monkeypatch):
    # In process (Tk on the main thread): one episode, reading the Tk photo of every step back.
    monkeypatch.setenv("DISPLAY", display)
    seen = []

    def recorder(positions):
        def on_show(t, photo):
            r, c = render.cell_center(positions[t], 20)
            seen.append((t, tuple(int(v) for v in photo.get(c, r)), (photo.height(), photo.width(), 3)))

        return on_show

    positions = [(0, 0), (1, 0), (2, 0), (3, 0), (3, 1), (3, 2), (2, 2)]
    shown = viewer.view("paper-5x5", positions, delay_ms=5, once=True, cell_px=20, on_show=recorder(positions))
    assert shown == 7 and [t for t, *_ in seen] == list(range(7))
    for _, rgb, shape in seen:
        assert close(rgb, RED, 0) and shape == render.frame_shape((5, 5), 20)
    # --frames counts every step shown, across the loop back to the start
    seen.clear()
    corridor = [(0, 0), (0, 1), (0, 2), (0, 3)]
    assert viewer.view("corridor-1x4", corridor, delay_ms=1, frames=6, cell_px=20, on_show=recorder(corridor)) == 6
    assert [t for t, *_ in seen] == [0, 1, 2, 3, 0, 1]
    assert all(close(rgb, RED, 0) for _, rgb, _ in seen)
    # an error inside the animation ends the window and is raised, not left hanging

    def boom(t, photo):
        raise KeyError("boom")

    with pytest.raises(KeyError, match="boom"):
        viewer.view("corridor-1x4", corridor, delay_ms=1, cell_px=8, on_show=boom)


@needs_tk
def test_viewer_without_a_display_is_a_one_line_error(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    assert cli.main(["view", "--map", "corridor-1x4", "--policy", "none", "--frames", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxplan: error: cannot open a Tk window") and len(err.splitlines()) == 1


def test_png_of_a_hand_built_map_with_all_q_tied(tmp_path):
    # make_env_params maps (not only presets) render; all-tied Q draws dots, the walk loops
    cells = np.zeros((2, 3), np.int8)
    cells[1, 2] = C.GOAL
    cells[0, 1] = C.WALL
    params = make_env_params(cells, (0, 0), (1, 2))
    out = render.render_map_png(params, tmp_path / "tiny.png", q_table=np.zeros((2, 3, 4)))
    assert mpimg.imread(out).shape[:2] == render.png_shape((2, 3))
