"""Drawing the rendezvous: frames as uint8 RGB arrays (Pillow), episodes to GIF or MP4."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cbf_marl._validation import check_choice
from cbf_marl.errors import InvalidArgumentError, MissingDependencyError

COLOURS = {
    "background": (250, 250, 250),
    "robot": (40, 90, 200),
    "flagged": (220, 30, 30),
    "goal": (30, 160, 60),
    "trail": (170, 190, 230),
    "arrow": (60, 60, 60),
    "obstacle": (120, 120, 120),
}


def draw_frame(
    positions: np.ndarray,
    velocities: np.ndarray,
    *,
    goal: Sequence[float],
    r_s: float,
    extent: float,
    flagged: np.ndarray | None = None,
    trails: Sequence[np.ndarray] = (),
    size: int = 400,
    arrow_scale: float = 0.2,
    goals: np.ndarray | None = None,
    label: str = "",
    obstacles=None,
) -> np.ndarray:
    """One frame as a ``(size, size, 3)`` uint8 array.

    Robots are discs of radius ``r_s / 2`` (two discs touch at distance r_s), with velocity
    arrows (``arrow_scale`` s of motion) and trails; ``flagged`` robots (for example those
    whose QP had no solution) are red; the goal is a green cross.

    Args:
        positions, velocities: ``(N, 2)``.
        goal: the rendezvous point.
        r_s: safe distance, m.
        extent: half-width of the square shown around the goal, m.
        flagged: ``(N,)`` bool or None.
        trails: earlier ``(N, 2)`` positions, oldest first.
        size: image side in pixels.
        goals: ``(N, 2)`` per-robot goals, drawn as small green crosses (None: none).
        label: text in the top-left corner (scheme, time).
        obstacles: :class:`~cbf_marl.sources.Obstacles` drawn in grey (discs, walls, the box), or None.
    """
    from PIL import Image, ImageDraw

    centre = np.asarray(goal, dtype=float)
    scale = size / (2.0 * extent)

    def pixel(p: np.ndarray) -> tuple[float, float]:
        return (float((p[0] - centre[0]) * scale + size / 2), float(size / 2 - (p[1] - centre[1]) * scale))

    image = Image.new("RGB", (size, size), COLOURS["background"])
    draw = ImageDraw.Draw(image)
    if len(trails) > 1:
        history = np.stack(list(trails))
        for robot in range(positions.shape[0]):
            draw.line([pixel(p) for p in history[:, robot]], fill=COLOURS["trail"], width=1)
    if obstacles is not None:
        for x, y, r in obstacles.circles:
            left, top = pixel(np.array([x - r, y + r]))
            right, bottom = pixel(np.array([x + r, y - r]))
            draw.ellipse([left, top, right, bottom], fill=COLOURS["obstacle"])
        for x0, y0, x1, y1 in obstacles.segments:
            draw.line([pixel(np.array([x0, y0])), pixel(np.array([x1, y1]))], fill=COLOURS["obstacle"], width=3)
        if obstacles.box is not None:
            x0, y0, x1, y1 = obstacles.box
            corners = [np.array(c) for c in ((x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0))]
            draw.line([pixel(c) for c in corners], fill=COLOURS["obstacle"], width=3)
    gx, gy = pixel(centre)
    draw.line([(gx - 6, gy - 6), (gx + 6, gy + 6)], fill=COLOURS["goal"], width=2)
    draw.line([(gx - 6, gy + 6), (gx + 6, gy - 6)], fill=COLOURS["goal"], width=2)
    for point in () if goals is None else np.asarray(goals):
        x, y = pixel(point)
        draw.line([(x - 3, y - 3), (x + 3, y + 3)], fill=COLOURS["goal"], width=1)
        draw.line([(x - 3, y + 3), (x + 3, y - 3)], fill=COLOURS["goal"], width=1)
    radius = max(1.5, 0.5 * r_s * scale)
    flags = np.zeros(positions.shape[0], dtype=bool) if flagged is None else np.asarray(flagged, dtype=bool)
    for p, v, flag in zip(positions, velocities, flags, strict=True):
        x, y = pixel(p)
        colour = COLOURS["flagged"] if flag else COLOURS["robot"]
        draw.ellipse([x - radius, y - radius, x + radius, y + radius], fill=colour)
        tx, ty = pixel(p + arrow_scale * v)
        draw.line([(x, y), (tx, ty)], fill=COLOURS["arrow"], width=1)
    if label:
        draw.text((6, 4), label, fill=COLOURS["arrow"])
    return np.asarray(image, dtype=np.uint8)


def save_animation(frames: Sequence[np.ndarray], path: str | Path, *, fps: int = 20) -> Path:
    """Write frames (``(H, W, 3)`` uint8) to ``.gif`` (Pillow) or ``.mp4`` (imageio with ffmpeg)."""
    path = Path(path)
    if not frames:
        raise InvalidArgumentError("frames: need at least one frame, got none")
    if path.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    elif path.suffix.lower() == ".mp4":
        try:
            import imageio.v2 as imageio
        except ImportError as error:
            raise MissingDependencyError("writing MP4 needs imageio and imageio-ffmpeg", extra="video") from error
        imageio.mimsave(path, list(frames), fps=fps)
    else:
        raise InvalidArgumentError(f"path must end in .gif or .mp4, got {path.name!r}")
    return path


def record_episode(env, policy, path: str | Path, *, seed: int | None = None, fps: int = 20) -> Path:
    """Run one episode of a PettingZoo parallel env made with ``render_mode="rgb_array"`` and
    write it to ``path`` (GIF or MP4). ``policy(observations) -> actions`` (dicts by agent)."""
    observations, _ = env.reset(seed=seed)
    frames = [env.render()]
    while env.agents:
        observations, *_ = env.step(policy(observations))
        frames.append(env.render())
    return save_animation(frames, path, fps=fps)


def render_schemes(
    scenario,
    schemes: Sequence[str],
    path: str | Path,
    *,
    seed: int = 0,
    steps: int | None = None,
    every: int = 4,
    fps: int = 20,
    size: int = 360,
    compute: str = "auto",
    liveness: Sequence[str] = ("none",),
    discrete_time: bool = True,
    frame_velocity=None,
    **changes,
) -> Path:
    """Run ``scenario`` under each of ``schemes`` from the same seeded initial state (PD nominal
    inputs toward the goals) and write the runs side by side to ``path`` (``.gif``/``.mp4``):
    :func:`scheme_frames`, then :func:`save_animation`. ``cbf-marl render`` calls it."""
    if Path(path).suffix.lower() not in (".gif", ".mp4"):
        raise InvalidArgumentError(f"path must end in .gif or .mp4, got {Path(path).name!r}")
    frames = scheme_frames(
        scenario,
        schemes,
        seed=seed,
        steps=steps,
        every=every,
        size=size,
        compute=compute,
        liveness=liveness,
        discrete_time=discrete_time,
        frame_velocity=frame_velocity,
        **changes,
    )
    return save_animation(frames, path, fps=fps)


def scheme_frames(
    scenario,
    schemes: Sequence[str],
    *,
    seed: int = 0,
    steps: int | None = None,
    every: int = 4,
    size: int = 360,
    compute: str = "auto",
    liveness: Sequence[str] = ("none",),
    discrete_time: bool = True,
    frame_velocity=None,
    **changes,
) -> list[np.ndarray]:
    """Frames ``(size, k (size + 2) - 2, 3)`` of ``scenario`` under each of the ``k`` schemes,
    side by side, every ``every`` steps from one seeded initial state (the scenario's sensing
    radius, if it has one, for every filter).

    Robots whose QP had no solution at that step are red; each panel is labelled with its
    scheme, the time and the no-solution robot-steps so far; per-robot goals are small green
    crosses. With several ``liveness`` methods (:mod:`cbf_marl.liveness`), each scheme runs with
    each, side by side (the centralized QP only as it is). ``changes`` go to
    :func:`~cbf_marl.scenarios.make_scenario` (``n_agents``, ``gamma``, ...). ``discrete_time``:
    the sampled-data rows for the scenario's ``dt`` (default) or the paper's (False).
    ``frame_velocity``: every filter's rows in a moving frame (:class:`~cbf_marl.shield.CBFShield`'s).
    """
    from cbf_marl import liveness as liveness_module
    from cbf_marl.engine import RendezvousEngine
    from cbf_marl.scenarios import make_scenario
    from cbf_marl.shield import CBFShield, ShieldedEngine, filter_schemes, sampled_params

    if isinstance(schemes, str) or not schemes:
        raise InvalidArgumentError(f"schemes: need a list of one or more scheme names, got {schemes!r}")
    for name in schemes:
        check_choice("schemes", name, filter_schemes())
    for method in liveness:
        check_choice("liveness", method, liveness_module.names())
    sc = make_scenario(scenario, **changes)
    steps = sc.max_cycles if steps is None else int(steps)
    radius = getattr(sc, "sensing_radius", None)
    params = sampled_params(sc.cbf, sc.dt, discrete_time)
    runs = []
    for scheme, method in liveness_module.cells(schemes, liveness):
        name = scheme if method == "none" else f"{scheme} + {method}"
        shield = CBFShield(scheme, params, neighbors=radius, compute=compute, liveness=method,
                           frame_velocity=frame_velocity)  # fmt: skip
        engine = RendezvousEngine(sc, 1, compute=compute)
        shielded = ShieldedEngine(engine, shield)
        shielded.reset([seed])
        positions, velocities, flags = [engine.positions[0]], [engine.velocities[0]], [np.zeros(sc.n_agents, bool)]
        for _ in range(steps):
            _, out = shielded.step(sc.nominal_input(engine.positions, engine.velocities, engine.goals))
            assert out is not None
            positions.append(engine.positions[0])
            velocities.append(engine.velocities[0])
            flags.append(~out.result.feasible[0])
        runs.append((name, np.stack(positions), np.stack(velocities), np.stack(flags), engine.goals[0]))
    shared_goal = sc.name in ("paper_1d", "paper_2d", "robot_experiment")
    frames = []
    for t in range(0, steps + 1, every):
        panels = []
        for name, path_p, path_v, path_flags, goals in runs:
            label = f"{name} | t = {t * sc.dt:.2f} s | no-solution robot-steps: {int(path_flags[: t + 1].sum())}"
            panels.append(draw_frame(
                path_p[t], path_v[t], goal=sc.goal, r_s=sc.cbf.r_s, extent=sc.extent, flagged=path_flags[t],
                trails=list(path_p[max(0, t - 40) : t + 1 : 4]), size=size, label=label,
                goals=None if shared_goal else goals, obstacles=sc.obstacles,
            ))  # fmt: skip
        rule = np.full((size, 2, 3), 160, dtype=np.uint8)  # a grey line between panels
        frames.append(np.concatenate([part for panel in panels for part in (rule, panel)][1:], axis=1))
    return frames
