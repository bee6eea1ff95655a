"""Headless frames of the three envs and the GIF/MP4 episode CLI."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from envs import make_env
from envs.render import main, render_frame, save_episode

NAMES = ("rover_tower", "treasure_collection", "grouped_treasure_collection")
REPO = Path(__file__).resolve().parents[1]


def state_of(name: str, seed: int = 0, steps: int = 0) -> dict[str, np.ndarray]:
    env = make_env(name)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step({a: int(rng.integers(5)) for a in env.agents})
    return env.world_state()


@pytest.mark.parametrize("name", NAMES)
def test_frame_shape_dtype_and_content(name):
    frame = render_frame(name, state_of(name, steps=3))
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    # Not a blank canvas: entities are drawn in several colours.
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 20
    small = render_frame(name, state_of(name), size=96)
    assert small.shape == (96, 96, 3)


@pytest.mark.parametrize("name", NAMES)
def test_frame_changes_with_agent_position(name):
    state = state_of(name, seed=1)
    moved = {k: v.copy() for k, v in state.items()}
    moved["agent_pos"][0] += 0.3
    assert not np.array_equal(
        render_frame(name, state, extent=1.5), render_frame(name, moved, extent=1.5)
    )
    # The same state draws the same frame.
    assert np.array_equal(render_frame(name, state), render_frame(name, state))


def test_rover_tower_frame_shows_messages_and_goals():
    state = state_of("rover_tower", seed=2)
    frames = [render_frame("rover_tower", state, extent=1.3)]
    spoken = {k: v.copy() for k, v in state.items()}
    spoken["agent_comm"][4] = np.eye(5)[3]
    frames.append(render_frame("rover_tower", spoken, extent=1.3))
    regoal = {k: v.copy() for k, v in state.items()}
    regoal["tower_goal"][0] = (regoal["tower_goal"][0] + 1) % 6
    frames.append(render_frame("rover_tower", regoal, extent=1.3))
    assert not np.array_equal(frames[0], frames[1])
    assert not np.array_equal(frames[0], frames[2])


@pytest.mark.parametrize("name", ["treasure_collection", "grouped_treasure_collection"])
def test_treasure_frames_show_holding_alive_and_types(name):
    state = state_of(name, seed=3)
    base = render_frame(name, state, extent=1.3)
    holding = {k: v.copy() for k, v in state.items()}
    holding["holding"][0] = 1
    assert not np.array_equal(base, render_frame(name, holding, extent=1.3))
    retyped = {k: v.copy() for k, v in state.items()}
    retyped["treasure_type"][0] = 1 - retyped["treasure_type"][0]
    assert not np.array_equal(base, render_frame(name, retyped, extent=1.3))
    # A treasure just picked up sits at (-999, -999), dead: it is simply not drawn.
    picked = {k: v.copy() for k, v in state.items()}
    picked["treasure_alive"][0] = False
    picked["treasure_pos"][0] = -999.0
    gone = render_frame(name, picked, extent=1.3)
    assert not np.array_equal(base, gone)
    assert gone.shape == base.shape


def test_grouped_frame_shows_teams():
    state = state_of("grouped_treasure_collection", seed=4)
    swapped = {k: v.copy() for k, v in state.items()}
    swapped["treasure_team"] = 1 - swapped["treasure_team"]
    assert not np.array_equal(
        render_frame("grouped_treasure_collection", state, extent=1.3),
        render_frame("grouped_treasure_collection", swapped, extent=1.3),
    )


def test_view_grows_to_fit_far_agents():
    state = state_of("treasure_collection", seed=5)
    state["agent_pos"][0] = [4.0, -3.0]
    frame = render_frame("treasure_collection", state)
    # The view grows to a half-width of 4.2 (the farthest coordinate plus a margin), so the
    # far collector's grey body is centred at pixel (row, col) = (343, 390).
    extent = 4.2
    col = round((4.0 + extent) / (2 * extent) * 400)
    row = round((extent + 3.0) / (2 * extent) * 400)
    assert np.abs(frame[row, col].astype(int) - [215, 215, 215]).sum() < 12
    fixed = render_frame("treasure_collection", state, extent=1.25)
    assert np.abs(fixed[row, col].astype(int) - [215, 215, 215]).sum() >= 12


def test_bad_inputs_raise_value_error():
    state = state_of("rover_tower")
    with pytest.raises(ValueError, match="unknown scenario"):
        render_frame("simple_spread", state)
    with pytest.raises(ValueError, match="lacks"):
        render_frame("rover_tower", {k: v for k, v in state.items() if k != "agent_comm"})
    bad = dict(state, landmark_pos=np.zeros((6, 3)))
    with pytest.raises(ValueError, match="landmark_pos"):
        render_frame("rover_tower", bad)
    with pytest.raises(ValueError, match="size"):
        render_frame("rover_tower", state, size=4)
    with pytest.raises(ValueError, match="treasure_team"):
        render_frame("grouped_treasure_collection", state_of("treasure_collection"))


@pytest.mark.parametrize("name", NAMES)
def test_parallel_env_render_is_render_frame_of_world_state(name):
    env = make_env(name, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert np.array_equal(frame, render_frame(name, env.world_state()))


def test_cli_writes_a_readable_gif(tmp_path):
    out = tmp_path / "episode.gif"
    assert (
        main(
            [
                "treasure_collection",
                "--out",
                str(out),
                "--steps",
                "6",
                "--seed",
                "1",
                "--size",
                "120",
            ]
        )
        == 0
    )
    with Image.open(out) as gif:
        assert gif.format == "GIF" and gif.size == (120, 120)
        assert gif.n_frames == 7  # the reset state and one frame per step
        gif.seek(0)
        first = np.asarray(gif.convert("RGB"))
        gif.seek(6)
        last = np.asarray(gif.convert("RGB"))
    assert not np.array_equal(first, last)


def test_cli_as_module_with_a_given_policy(tmp_path):
    out = tmp_path / "rt.gif"
    log = tmp_path / "calls.txt"
    (tmp_path / "logged_policy.py").write_text(
        "def act(obs):\n"
        f"    with open({str(log)!r}, 'a') as f:\n"
        "        f.write(','.join(sorted(obs)) + '\\n')\n"
        "    return {agent: 0 for agent in obs}\n"
    )
    env = dict(os.environ, PYTHONPATH=str(tmp_path))  # the policy module; envs is installed
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "envs.render",
            "rover_tower",
            "--out",
            str(out),
            "--steps",
            "3",
            "--seed",
            "0",
            "--size",
            "64",
            "--policy",
            "logged_policy:act",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    with Image.open(out) as gif:
        assert gif.n_frames == 4 and gif.size == (64, 64)
    calls = log.read_text().splitlines()
    assert len(calls) == 3
    agents = [f"rover_{i}" for i in range(4)] + [f"tower_{i}" for i in range(4)]
    assert calls[0].split(",") == sorted(agents)


def test_mp4_needs_imageio_ffmpeg(tmp_path):
    out = tmp_path / "episode.mp4"
    has_ffmpeg = all(importlib.util.find_spec(m) for m in ("imageio", "imageio_ffmpeg"))
    status = main(["rover_tower", "--out", str(out), "--steps", "2", "--size", "64"])
    if has_ffmpeg:
        assert status == 0 and out.stat().st_size > 0
    else:
        assert status == 2 and not out.exists()


def test_save_episode_rejects_unknown_formats(tmp_path):
    with pytest.raises(ValueError, match=".gif or .mp4"):
        save_episode("rover_tower", tmp_path / "episode.avi", steps=1)
