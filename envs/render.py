"""Headless rendering of the particle worlds, and a CLI that saves an episode as GIF/MP4.

Frames are drawn with PIL straight from a world-state dict (the layout of
``env.world_state()``), so rendering needs no display, no window system and no OpenGL, and
any recorded or injected state can be drawn, not only the live one.

Which function draws a scenario is the scenario's declaration: its class attribute ``drawing``,
``"module:function"`` naming ``function(canvas, state, name)`` (this module's
:func:`draw_rover_tower`, :func:`draw_treasure_collection` and
:func:`draw_grouped_treasure_collection` for the built-in ones), which gets a :class:`Canvas` and
the state's fields the scenario's ``state_fields`` list, checks their shapes and draws.

Run an episode and save it::

    python -m envs.render rover_tower --out episode.gif --steps 25 --seed 0
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from .registry import ENV_NAMES, scenario_class

__all__ = [
    "SCENARIOS",
    "Canvas",
    "draw_grouped_treasure_collection",
    "draw_rover_tower",
    "draw_treasure_collection",
    "render_frame",
    "rollout_states",
    "save_episode",
    "main",
]

#: The registered scenario names (live; those without a ``drawing`` are refused by
#: :func:`render_frame`).
SCENARIOS = ENV_NAMES

# Sizes from the spec, in world units: they set the drawn radii.
_ROVER_SIZE = 0.075
_TOWER_SIZE = 0.075
_LANDMARK_SIZE = 0.04
_COLLECTOR_SIZE = 0.05
_DEPOSIT_SIZE = 0.075
_TREASURE_SIZE = 0.025
# Rover-Tower rewards d² < 0.1725, so the bonus zone is a disc of radius sqrt(0.1725).
_GOAL_RADIUS = math.sqrt(0.1725)
# Treasures picked up this step are parked far away; anything past this is "not on the map".
_PARKED = 100.0

# Okabe-Ito colours: distinguishable with the common colour-vision deficiencies.
_PAIR_COLOURS = [
    (0, 114, 178),
    (213, 94, 0),
    (0, 158, 115),
    (204, 121, 167),
    (230, 159, 0),
    (86, 180, 233),
    (240, 228, 66),
    (120, 120, 120),
]
_TYPE_COLOURS = [(0, 114, 178), (213, 94, 0), (0, 158, 115), (230, 159, 0)]
_TEAM_COLOURS = [(40, 40, 40), (204, 121, 167), (0, 158, 115), (230, 159, 0)]
_BACKGROUND = (250, 250, 247)
_INK = (30, 30, 30)
_EMPTY_HANDED = (215, 215, 215)
# Drawn at this multiple of the output size, then downsampled: PIL draws without antialiasing.
_SUPERSAMPLE = 2


class Canvas:
    """Maps world coordinates to pixels of a square, supersampled RGB image; what a drawing
    function draws on (``disc``, ``square``, ``line``, ``text``, ``velocity`` take world
    coordinates and sizes; ``draw`` is the underlying ``PIL.ImageDraw``)."""

    def __init__(self, size: int, extent: float):
        self.px = size * _SUPERSAMPLE
        self.extent = extent
        self.image = Image.new("RGB", (self.px, self.px), _BACKGROUND)
        # RGBA drawing on an RGB image alpha-blends fills, which the goal zones rely on.
        self.draw = ImageDraw.Draw(self.image, "RGBA")
        self.font = ImageFont.load_default(size=max(8, self.px // 40))

    def xy(self, p) -> tuple[float, float]:
        scale = self.px / (2.0 * self.extent)
        return (float(p[0]) + self.extent) * scale, (self.extent - float(p[1])) * scale

    def r(self, radius: float, minimum: float = 2.0) -> float:
        return max(radius * self.px / (2.0 * self.extent), minimum * _SUPERSAMPLE)

    def disc(self, p, radius, fill, outline=None, width=1.0):
        x, y = self.xy(p)
        r = self.r(radius)
        self.draw.ellipse(
            (x - r, y - r, x + r, y + r),
            fill=fill,
            outline=outline,
            width=max(1, round(width * _SUPERSAMPLE)),
        )

    def square(self, p, half, fill, outline=None, width=1.0):
        x, y = self.xy(p)
        h = self.r(half)
        self.draw.rectangle(
            (x - h, y - h, x + h, y + h),
            fill=fill,
            outline=outline,
            width=max(1, round(width * _SUPERSAMPLE)),
        )

    def line(self, a, b, fill, width=1.0):
        self.draw.line(
            (self.xy(a), self.xy(b)), fill=fill, width=max(1, round(width * _SUPERSAMPLE))
        )

    def text(self, p, s, fill=_INK, offset=(0.0, 0.0), anchor="mm"):
        x, y = self.xy(p)
        self.draw.text(
            (x + offset[0] * _SUPERSAMPLE, y + offset[1] * _SUPERSAMPLE),
            s,
            fill=fill,
            font=self.font,
            anchor=anchor,
        )

    def velocity(self, p, v):
        # A short tick along the velocity shows where an agent is heading without cluttering.
        if float(np.hypot(*v)) > 1e-6:
            self.line(p, np.asarray(p) + 0.15 * np.asarray(v), fill=(60, 60, 60, 200), width=1.5)

    def finish(self, caption: str | None) -> np.ndarray:
        if caption:
            self.draw.text(
                (6 * _SUPERSAMPLE, 4 * _SUPERSAMPLE),
                caption,
                fill=_INK,
                font=self.font,
                anchor="la",
            )
        size = self.px // _SUPERSAMPLE
        return np.asarray(self.image.resize((size, size), Image.LANCZOS), dtype=np.uint8)


def _visible(p) -> bool:
    return bool(np.all(np.abs(np.asarray(p)) < _PARKED))


def _check_state(scenario_name: str, state: Mapping[str, np.ndarray]):
    """The scenario's drawing function and the state's fields it lists, as arrays."""
    cls = scenario_class(scenario_name)
    if cls.drawing is None:
        raise ValueError(f"scenario {scenario_name!r} has no drawing (its class sets none)")
    required = list(cls().state_fields)
    missing = [k for k in required if k not in state]
    if missing:
        raise ValueError(f"{scenario_name} state lacks {missing}; it needs {required}")
    module, _, attr = cls.drawing.partition(":")
    draw = getattr(importlib.import_module(module), attr)
    return draw, {k: np.asarray(state[k]) for k in required}


def _expect_shapes(scenario_name: str, s: Mapping[str, np.ndarray], expect: dict) -> None:
    for k, shape in expect.items():
        if s[k].shape != shape:
            raise ValueError(
                f"{scenario_name} state field {k!r} has shape {s[k].shape}, expected {shape}"
            )


def draw_rover_tower(c: Canvas, s: dict[str, np.ndarray], scenario_name: str) -> None:
    """Draws a Rover-Tower state (see :func:`render_frame`); any number of pairs."""
    n = s["agent_pos"].shape[0]
    n_rovers = s["tower_rover"].shape[0]
    expect = {
        "agent_pos": (n, 2),
        "agent_vel": (n, 2),
        "agent_comm": (n, s["agent_comm"].shape[-1]),
        "landmark_pos": (s["landmark_pos"].shape[0], 2),
        "tower_rover": (n_rovers,),
        "tower_goal": (n_rovers,),
    }
    if 2 * n_rovers != n:
        raise ValueError(f"{scenario_name} state has {n} agents but {n_rovers} towers")
    _expect_shapes(scenario_name, s, expect)
    _draw_rover_tower(c, s)


def draw_treasure_collection(c: Canvas, s: dict[str, np.ndarray], scenario_name: str) -> None:
    """Draws a CTC state (see :func:`render_frame`); any numbers of agents and treasures."""
    _check_treasures(scenario_name, s)
    _draw_treasures(c, s, grouped=False)


def draw_grouped_treasure_collection(
    c: Canvas, s: dict[str, np.ndarray], scenario_name: str
) -> None:
    """Draws a Grouped CTC state (see :func:`render_frame`); any number of teams."""
    _check_treasures(scenario_name, s)
    _draw_treasures(c, s, grouped=True)


def _check_treasures(scenario_name: str, s: dict[str, np.ndarray]) -> None:
    n = s["agent_pos"].shape[0]
    n_t = s["treasure_pos"].shape[0]
    expect = {
        "agent_pos": (n, 2),
        "agent_vel": (n, 2),
        "treasure_pos": (n_t, 2),
        "treasure_type": (n_t,),
        "treasure_alive": (n_t,),
    }
    if "treasure_team" in s:
        expect["treasure_team"] = (n_t,)
    n_col = s["holding"].shape[0] if s["holding"].ndim == 1 else -1
    if not 0 < n_col < n:
        raise ValueError(
            f"{scenario_name} state: holding must be (n_collectors,) with "
            f"fewer collectors than the {n} agents, got {s['holding'].shape}"
        )
    _expect_shapes(scenario_name, s, expect)


def _draw_rover_tower(c: Canvas, s: dict[str, np.ndarray]) -> None:
    pos, vel, comm = s["agent_pos"], s["agent_vel"], s["agent_comm"]
    n_pairs = s["tower_rover"].shape[0]
    colour = [_PAIR_COLOURS[i % len(_PAIR_COLOURS)] for i in range(n_pairs)]
    # Bonus zones first, so everything else is drawn on top of them.
    for i in range(n_pairs):
        goal = s["landmark_pos"][s["tower_goal"][i]]
        c.disc(goal, _GOAL_RADIUS, fill=(*colour[i], 28), outline=(*colour[i], 110), width=1)
    for j, p in enumerate(s["landmark_pos"]):
        c.disc(p, _LANDMARK_SIZE, fill=(150, 150, 150), outline=_INK)
        c.text(p, f"L{j}", offset=(0, -14), fill=(110, 110, 110))
    for i in range(n_pairs):
        # Towers may share a goal: each draws its own ring, a little larger than the last.
        goal = s["landmark_pos"][s["tower_goal"][i]]
        shared = int(np.sum(s["tower_goal"][:i] == s["tower_goal"][i]))
        c.disc(goal, _LANDMARK_SIZE * (1.5 + 0.6 * shared), fill=None, outline=colour[i], width=2.5)
    for i in range(n_pairs):
        rover, tower = int(s["tower_rover"][i]), n_pairs + i
        goal = s["landmark_pos"][s["tower_goal"][i]]
        c.line(pos[rover], goal, fill=(*colour[i], 90), width=1)
        c.square(pos[tower], _TOWER_SIZE, fill=colour[i], outline=_INK, width=1.5)
        c.text(pos[tower], f"T{i}", fill=(255, 255, 255))
        _draw_message(c, pos[tower], comm[tower], colour[i])
        c.disc(pos[rover], _ROVER_SIZE, fill=colour[i], outline=_INK, width=1.5)
        c.text(pos[rover], f"R{rover}", fill=(255, 255, 255))
        c.velocity(pos[rover], vel[rover])


def _draw_message(c: Canvas, p, message: np.ndarray, colour) -> None:
    """Draws a tower's one-hot message as a row of cells above it, the sent symbol filled."""
    n = message.shape[0]
    x, y = c.xy(p)
    cell = c.r(_TOWER_SIZE) * 2.0 / n
    top = y - c.r(_TOWER_SIZE) - cell * 1.6
    for k in range(n):
        x0 = x - cell * n / 2 + k * cell
        filled = message[k] > 0.5
        c.draw.rectangle(
            (x0, top, x0 + cell, top + cell),
            fill=colour if filled else (255, 255, 255),
            outline=_INK,
            width=max(1, _SUPERSAMPLE // 2),
        )


def _draw_treasures(c: Canvas, s: dict[str, np.ndarray], grouped: bool) -> None:
    n_col = s["holding"].shape[0]
    n = s["agent_pos"].shape[0]
    pos, vel = s["agent_pos"], s["agent_vel"]
    team = None
    if grouped:
        # GCTC: agent k of a role is in team k // 2; deposit k has colour k % 2.
        team = np.concatenate([np.arange(n_col) // 2, np.arange(n - n_col) // 2])
    for j, p in enumerate(s["treasure_pos"]):
        if not s["treasure_alive"][j] or not _visible(p):
            continue
        fill = _TYPE_COLOURS[int(s["treasure_type"][j]) % len(_TYPE_COLOURS)]
        if grouped:
            ring = _TEAM_COLOURS[int(s["treasure_team"][j]) % len(_TEAM_COLOURS)]
            c.disc(p, _TREASURE_SIZE * 1.6, fill=fill, outline=ring, width=2.5)
        else:
            c.disc(p, _TREASURE_SIZE, fill=fill, outline=_INK)
    for d in range(n - n_col):
        k = n_col + d
        colour_index = d % 2 if grouped else d
        fill = _TYPE_COLOURS[colour_index % len(_TYPE_COLOURS)]
        outline = _TEAM_COLOURS[team[k] % len(_TEAM_COLOURS)] if grouped else _INK
        c.square(
            pos[k], _DEPOSIT_SIZE * 0.9, fill=fill, outline=outline, width=3 if grouped else 1.5
        )
        c.text(pos[k], f"D{d}", fill=(255, 255, 255))
        c.velocity(pos[k], vel[k])
    for i in range(n_col):
        outline = _TEAM_COLOURS[team[i] % len(_TEAM_COLOURS)] if grouped else _INK
        c.disc(
            pos[i],
            _COLLECTOR_SIZE,
            fill=_EMPTY_HANDED,
            outline=outline,
            width=3 if grouped else 1.5,
        )
        held = int(s["holding"][i])
        if held >= 0:
            c.disc(pos[i], _COLLECTOR_SIZE * 0.55, fill=_TYPE_COLOURS[held % len(_TYPE_COLOURS)])
        c.text(pos[i], f"C{i}", offset=(0, -c.r(_COLLECTOR_SIZE) / _SUPERSAMPLE - 7))
        c.velocity(pos[i], vel[i])


def _auto_extent(scenario_name: str, states: Sequence[Mapping[str, np.ndarray]]) -> float:
    # Every position field ("..._pos", [..., 2]) is fitted; a misshapen one is left to the
    # drawing function's check.
    pts = []
    for s in states:
        for key, value in s.items():
            value = np.asarray(value)
            if key.endswith("_pos") and value.ndim >= 1 and value.shape[-1] == 2:
                pts.append(value.reshape(-1, 2))
    allp = np.concatenate(pts) if pts else np.zeros((0, 2))
    allp = allp[np.all(np.abs(allp) < _PARKED, axis=1)]
    far = float(np.abs(allp).max()) if allp.size else 1.0
    # Fixed 1.25 shows the whole spawn square with room for the goal zones; grow only if needed.
    return max(1.25, far + 0.2)


def render_frame(
    scenario_name: str,
    state: Mapping[str, np.ndarray],
    *,
    size: int = 400,
    extent: float | None = None,
    caption: str | None = None,
) -> np.ndarray:
    """Draws one world state as an RGB image, with no display.

    Rover-Tower: each rover/tower pair has a colour; towers are squares topped by their
    message cells (the sent symbol filled), rovers discs, landmarks grey with a ring in the
    colour of every tower whose goal they are, and a faint disc for the reward bonus zone.
    CTC: treasures and deposits take their type's colour; a collector carries a dot of the
    type it holds. Grouped CTC additionally outlines agents and treasures in their team's
    colour. Treasures parked off-map after a pickup are not drawn.

    Other registered scenarios are drawn by the function their class's ``drawing`` names.

    Args:
        scenario_name: a registered scenario with a drawing: ``"rover_tower"``,
            ``"treasure_collection"``, ``"grouped_treasure_collection"``, ...
        state: the world state, as ``env.world_state()`` returns it (fields the scenario's
            ``state_fields`` does not list are ignored).

    Keyword Args:
        size: width and height of the frame in pixels. Defaults to ``400``.
        extent: half-width of the shown square of the world, centred on the origin.
            Defaults to ``None``: 1.25, grown to fit the entities (the ``..._pos`` fields) of
            this state.
        caption: text drawn in the top-left corner (e.g. the step). Defaults to ``None``.

    Returns:
        ``np.ndarray`` of shape ``(size, size, 3)`` and dtype ``uint8``.

    Raises:
        ValueError: unknown scenario or one without a drawing, missing field or badly shaped
            field.

    Examples:
        >>> import numpy as np
        >>> from envs.render import render_frame
        >>> rng = np.random.default_rng(0)
        >>> state = {"agent_pos": rng.uniform(-1, 1, (8, 2)), "agent_vel": np.zeros((8, 2)),
        ...          "agent_comm": np.eye(8, 5), "landmark_pos": rng.uniform(-1, 1, (6, 2)),
        ...          "tower_rover": np.array([2, 0, 1, 3]), "tower_goal": np.array([0, 5, 5, 1])}
        >>> frame = render_frame("rover_tower", state, size=128)
        >>> frame.shape, frame.dtype
        ((128, 128, 3), dtype('uint8'))
    """
    if not isinstance(size, (int, np.integer)) or size < 16:
        raise ValueError(f"size must be an int >= 16, got {size!r}")
    draw, s = _check_state(scenario_name, state)
    if extent is None:
        extent = _auto_extent(scenario_name, [s])
    elif not extent > 0:
        raise ValueError(f"extent must be positive, got {extent!r}")
    canvas = Canvas(int(size), float(extent))
    draw(canvas, s, scenario_name)
    return canvas.finish(caption)


Policy = Callable[[dict[str, np.ndarray]], Mapping[str, int]]


def rollout_states(
    name: str, *, steps: int, seed: int = 0, policy: Policy | None = None, **env_kwargs
) -> tuple[list[dict[str, np.ndarray]], list[dict[str, float]]]:
    """Runs one episode of a PettingZoo env and records its world states.

    Args:
        name: a scenario name, as for ``envs.make_env``.

    Keyword Args:
        steps: number of steps to run (stops early if every agent is done).
        seed: seeds the env's reset and the random policy. Defaults to ``0``.
        policy: maps the observation dict to an action dict. Defaults to ``None``: uniform
            random actions.
        **env_kwargs: passed to ``envs.make_env``.

    Returns:
        ``(states, rewards)``: ``steps + 1`` world states (the reset state first) and the
        reward dict of every step.

    Examples:
        >>> from envs.render import rollout_states
        >>> states, rewards = rollout_states("rover_tower", steps=3)
        >>> len(states), len(rewards)
        (4, 3)
    """
    from envs import make_env  # the core is only needed to run episodes, not to draw

    env = make_env(name, **env_kwargs)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    states, rewards = [env.world_state()], []
    for _ in range(steps):
        if not env.agents:
            break
        if policy is None:
            actions = {a: int(rng.integers(env.action_space(a).n)) for a in env.agents}
        else:
            actions = {a: int(u) for a, u in policy(obs).items()}
        obs, rew, _, _, _ = env.step(actions)
        states.append(env.world_state())
        rewards.append({a: float(r) for a, r in rew.items()})
    env.close()
    return states, rewards


def save_episode(
    name: str,
    out: str | Path,
    *,
    steps: int = 25,
    seed: int = 0,
    size: int = 400,
    fps: int = 10,
    policy: Policy | None = None,
    **env_kwargs,
) -> Path:
    """Runs an episode and saves it as an animated GIF, or an MP4 when ``out`` ends in ``.mp4``.

    The view is fixed over the whole episode so that the frames do not jump.
    MP4 needs ``imageio`` with the ``imageio-ffmpeg`` plugin; GIF needs only PIL.

    Args:
        name: a scenario name, as for ``envs.make_env``.
        out: the file to write.

    Keyword Args:
        steps: number of steps. Defaults to ``25``.
        seed: env and random-policy seed. Defaults to ``0``.
        size: frame width and height in pixels. Defaults to ``400``.
        fps: frames per second. Defaults to ``10``.
        policy: as for :func:`rollout_states`. Defaults to ``None`` (uniform random).
        **env_kwargs: passed to ``envs.make_env``.

    Returns:
        The path written.

    Examples:
        >>> import tempfile, os
        >>> from envs.render import save_episode
        >>> path = save_episode("treasure_collection", os.path.join(tempfile.mkdtemp(), "e.gif"),
        ...                     steps=2, size=64)
        >>> path.suffix
        '.gif'
    """
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"output must end in .gif or .mp4, got {out.name!r}")
    if fps < 1:
        raise ValueError(f"fps must be >= 1, got {fps}")
    writer = _mp4_writer() if suffix == ".mp4" else None  # fail before running the episode
    states, rewards = rollout_states(name, steps=steps, seed=seed, policy=policy, **env_kwargs)
    extent = _auto_extent(name, states)
    frames = []
    for t, st in enumerate(states):
        caption = f"{name}  t={t}"
        if t > 0:
            caption += f"  mean r={np.mean(list(rewards[t - 1].values())):+.2f}"
        frames.append(render_frame(name, st, size=size, extent=extent, caption=caption))
    out.parent.mkdir(parents=True, exist_ok=True)
    if writer is not None:
        writer(out, frames, fps)
    else:
        images = [Image.fromarray(f) for f in frames]
        images[0].save(
            out,
            save_all=True,
            append_images=images[1:],
            duration=max(1, round(1000 / fps)),
            loop=0,
            optimize=False,
        )
    return out


def _mp4_writer():
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (imageio needs it for MP4 but only says so late)
    except ImportError as err:
        raise RuntimeError(
            "MP4 output needs `pip install imageio imageio-ffmpeg`; "
            "or write a .gif, which needs only PIL"
        ) from err

    def write(path, frames, fps):
        # libx264 wants even sides and a macroblock multiple; keep the frames as drawn.
        imageio.mimwrite(path, frames, fps=fps, macro_block_size=1)

    return write


def _load_policy(spec: str) -> Policy:
    module, _, attr = spec.partition(":")
    if not module or not attr:
        raise ValueError(f"--policy must be 'module:function', got {spec!r}")
    return getattr(importlib.import_module(module), attr)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry: ``python -m envs.render NAME --out FILE [--steps T --seed S]``.

    Args:
        argv: the arguments, without the program name. Defaults to ``None`` (``sys.argv``).

    Returns:
        The exit status, 0 on success.

    Examples:
        >>> import tempfile, os
        >>> from envs.render import main
        >>> main(["rover_tower", "--out", os.path.join(tempfile.mkdtemp(), "e.gif"),
        ...       "--steps", "2", "--size", "64"])  # doctest: +ELLIPSIS
        wrote ...e.gif
        0
    """
    parser = argparse.ArgumentParser(
        prog="python -m envs.render", description="Save an episode of a particle env as GIF or MP4."
    )
    parser.add_argument("name", choices=SCENARIOS)
    parser.add_argument("--out", required=True, help="output file, .gif or .mp4")
    parser.add_argument("--steps", type=int, default=25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=400, help="frame side in pixels")
    parser.add_argument("--fps", type=int, default=10)
    parser.add_argument(
        "--policy",
        default=None,
        help="'module:function' mapping the observation dict to an action dict; "
        "uniform random if omitted",
    )
    args = parser.parse_args(argv)
    policy = _load_policy(args.policy) if args.policy else None
    try:
        path = save_episode(
            args.name,
            args.out,
            steps=args.steps,
            seed=args.seed,
            size=args.size,
            fps=args.fps,
            policy=policy,
        )
    except (ValueError, RuntimeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
