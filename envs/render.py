"""Software rendering of the tasks to RGB frames (no display needed).

:func:`render_frame` draws one state of one environment (what the environments' ``render()`` returns).
:class:`EpisodeRenderer` draws the frames of one episode for a person to read: the same arena with fading
trails of every agent and opponent, a caption (method, task, scenario, step, opponents left) above it and a
legend below it. Both draw with Pillow; text uses Pillow's built-in font, so no font file or display is needed.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from .tasks import TASKS

Colour = tuple[int, int, int]
Status = Literal["success", "failure", "timeout"]
"""How an episode ended: every opponent removed, an attacker at the base, the step limit."""

_BACKGROUND: Colour = (250, 250, 247)
_BAND: Colour = (255, 255, 255)
_WALL: Colour = (70, 70, 70)
_TEXT: Colour = (25, 25, 25)
_MUTED: Colour = (100, 100, 100)
_DIVIDER: Colour = (200, 200, 200)
_BASE: Colour = (198, 228, 196)
_BASE_EDGE: Colour = (60, 140, 70)
_AGENT: Colour = (40, 95, 200)
_AGENT_EDGE: Colour = (15, 40, 110)
_OPPONENT: Colour = (215, 50, 40)
_OPPONENT_EDGE: Colour = (120, 20, 15)
_STATUS_COLOUR: dict[str, Colour] = {"success": (30, 130, 50), "failure": (190, 30, 30), "timeout": (120, 90, 10)}
_REMOVED_FADE = 0.5
"""How far a removed opponent's marker fades toward the background."""
_TRAIL_FADE = (0.12, 0.6)
"""Opacity of the oldest and the newest trail segment."""

REFERENCE_SIZE = 512
"""Frame width the layout constants below are tuned for; other sizes scale them."""


@dataclass(frozen=True)
class _Roles:
    """What the agents and opponents of a task are called in captions and legends."""

    agent: str
    opponent: str
    opponents: str
    removed: str


_ROLES = {
    "predator-prey": _Roles("predator", "prey", "prey", "caught"),
    "defender-attacker": _Roles("defender", "attacker", "attackers", "intercepted"),
}
_GENERIC = _Roles("agent", "opponent", "opponents", "removed")


def task_name(task) -> str:
    """The registry name of a batched task object (``predator-prey`` / ``defender-attacker``), or its class name."""
    for spec in TASKS.values():
        if isinstance(task, spec.task_cls):
            return spec.name
    return type(task).__name__


@lru_cache(maxsize=16)
def _font(px: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    # Pillow's built-in font scales to any size where Pillow has FreeType; without it, a fixed bitmap font.
    return ImageFont.load_default(size=px)


def _fade(colour: Colour, alpha: np.ndarray | float, onto: Colour = _BACKGROUND) -> np.ndarray:
    """``colour`` blended onto ``onto`` with opacity ``alpha`` (any shape), as integer RGB ``(..., 3)``."""
    alpha = np.asarray(alpha, dtype=float)[..., None]
    return np.rint(np.asarray(onto) + alpha * (np.asarray(colour) - np.asarray(onto))).astype(int)


class _Arena:
    """Pixel geometry of the arena ``[-a, a]^2`` drawn as a ``size`` square with its top-left corner at ``top``."""

    def __init__(self, half: float, size: int, top: int = 0):
        self.half, self.size, self.top = half, size, top
        self.scale = size / (2.0 * half)

    def pixels(self, pos: np.ndarray) -> np.ndarray:
        """World positions ``(..., 2)`` to pixel ``(x, y)``, +y up."""
        return np.stack([(pos[..., 0] + self.half) * self.scale,
                         self.top + (self.half - pos[..., 1]) * self.scale], axis=-1)

    def radius(self, world: float) -> float:
        return max(world * self.scale, 2.0)


def _disc(draw: ImageDraw.ImageDraw, centre, r: float, fill, outline=None, width: int = 1) -> None:
    x, y = centre
    draw.ellipse((x - r, y - r, x + r, y + r), fill=None if fill is None else tuple(fill),
                 outline=None if outline is None else tuple(outline), width=width)


def _cross(draw: ImageDraw.ImageDraw, centre, r: float, colour, width: int) -> None:
    x, y = centre
    colour = tuple(colour)
    draw.line((x - r, y - r, x + r, y + r), fill=colour, width=width)
    draw.line((x - r, y + r, x + r, y - r), fill=colour, width=width)


def _draw_state(draw: ImageDraw.ImageDraw, arena: _Arena, task, env: int,
                trails: np.ndarray | None = None) -> None:
    """Walls, base, trails, opponents and agents of environment ``env``.

    :param trails: pixel positions of every agent then every opponent over the last steps, oldest first,
        ``(L, N + M, 2)``; ``None`` draws no trails
    """
    cfg = task.config
    _draw_arena(draw, arena, getattr(cfg, "base_radius", None))
    if trails is not None and len(trails) > 1:
        n, m = task.n_agents, trails.shape[1] - task.n_agents
        radii = [arena.radius(cfg.agent_size)] * n + [arena.radius(cfg.opponent_size)] * m
        _draw_trails(draw, trails, [_AGENT] * n + [_OPPONENT] * m, radii)
    _draw_entities(draw, arena, task, env)


def _draw_arena(draw: ImageDraw.ImageDraw, arena: _Arena, base_radius: float | None) -> None:
    unit = arena.size / REFERENCE_SIZE
    top, size = arena.top, arena.size
    draw.rectangle((0, top, size - 1, top + size - 1), fill=_BACKGROUND, outline=_WALL, width=max(1, round(3 * unit)))
    if base_radius is not None:
        _disc(draw, arena.pixels(np.zeros(2)), arena.radius(base_radius), _BASE, _BASE_EDGE, max(1, round(2 * unit)))


def _draw_entities(draw: ImageDraw.ImageDraw, arena: _Arena, task, env: int) -> None:
    """Alive opponents, agents, then a faded cross where each removed opponent fell: last, so that it shows even
    under the agent that has just caught it."""
    cfg, unit = task.config, arena.size / REFERENCE_SIZE
    alive = task.alive[env]
    opp = arena.pixels(task.opp_pos[env])
    r_opp = arena.radius(cfg.opponent_size)
    edge = max(1, round(1.5 * unit))
    for p in opp[alive]:
        _disc(draw, p, r_opp, _OPPONENT, _OPPONENT_EDGE, edge)
    r_agent = arena.radius(cfg.agent_size)
    for p in arena.pixels(task.agent_pos[env]):
        _disc(draw, p, r_agent, _AGENT, _AGENT_EDGE, edge)
    for p in opp[~alive]:
        _cross(draw, p, 1.2 * r_opp, _fade(_OPPONENT, _REMOVED_FADE), max(2, round(3 * unit)))


def _draw_trails(draw: ImageDraw.ImageDraw, trails: np.ndarray, colours: list[Colour], radii: list[float]) -> None:
    """One fading, thinning polyline per entity: segment ``k`` of ``L - 1`` (oldest first) gets opacity and width
    growing with ``k``."""
    steps = len(trails) - 1
    ramp = np.linspace(*_TRAIL_FADE, steps) if steps > 1 else np.array([_TRAIL_FADE[1]])
    for j, (colour, radius) in enumerate(zip(colours, radii)):
        shades = _fade(colour, ramp)
        widths = np.maximum(1, np.rint(radius * (0.4 + 0.6 * ramp))).astype(int)
        path = trails[:, j]
        for k in range(steps):
            (x0, y0), (x1, y1) = path[k], path[k + 1]
            if x0 == x1 and y0 == y1:
                continue
            draw.line((x0, y0, x1, y1), fill=tuple(shades[k]), width=int(widths[k]), joint="curve")


def render_frame(task, env: int = 0, size: int = REFERENCE_SIZE) -> np.ndarray:
    """Draw environment ``env`` of a batched task: walls, base (if any), removed opponents (faded crosses where
    they fell), alive opponents and agents. No trails or text: :class:`EpisodeRenderer` adds them.

    :param task: a batched task (:class:`envs.core.BatchedTask`)
    :param env: which environment of the batch
    :param size: width and height in pixels
    :return: ``(size, size, 3)`` uint8 frame, +y up
    """
    image = Image.new("RGB", (size, size), _BACKGROUND)
    _draw_state(ImageDraw.Draw(image), _Arena(task.config.arena_half_size, size), task, env)
    return np.asarray(image)


class EpisodeRenderer:
    """Frames of one episode with fading trails, a caption and a legend; feed it every state of the episode.

    Trails need the positions of the previous steps, so the renderer keeps them: call :meth:`frame` once per
    step, in order, from the first state of the episode on, and :meth:`reset` (or a new renderer) for the next.

    The caption has three lines: the label (with how the episode ended on its last frame), the task, scenario, step
    and opponents left, and the note. The legend below the arena names agents, opponents, removed opponents, the
    base (defender-attacker) and the trails.

    :param label: the method, first line of the caption (``"CPF-RGR"``, ``"Greedy (scripted)"``)
    :param size: width in pixels (the arena is a ``size`` square; caption and legend add bands above and below)
    :param trail: positions per trail, the current one included
    :param note: third line of the caption, e.g. the seed or the training update a frame was drawn at
    """

    def __init__(self, label: str = "", size: int = REFERENCE_SIZE, trail: int = 12, note: str = ""):
        if size < 128:
            raise ValueError(f"size must be >= 128 pixels, got {size}")
        if trail < 1:
            raise ValueError(f"trail must be >= 1, got {trail}")
        self.label, self.size, self.note = label, size, note
        self.unit = size / REFERENCE_SIZE
        self._fonts = {"title": _font(round(20 * self.unit)), "body": _font(round(15 * self.unit)),
                       "note": _font(round(13 * self.unit))}
        self._pad = round(8 * self.unit)
        self.caption_height = round((78 if note else 58) * self.unit)
        self.legend_height = round(30 * self.unit)
        self._history: deque[np.ndarray] = deque(maxlen=trail)

    @property
    def height(self) -> int:
        """Frame height: caption band, arena, legend band."""
        return self.caption_height + self.size + self.legend_height

    def reset(self) -> None:
        """Forget the trails (a new episode starts)."""
        self._history.clear()

    def frame(self, task, env: int = 0, status: Status | None = None) -> np.ndarray:
        """Record the current state of environment ``env`` and draw it.

        :param task: the batched task, at the state to draw
        :param env: which environment of the batch
        :param status: how the episode ended, on its last frame
        :return: ``(height, size, 3)`` uint8 frame
        """
        arena = _Arena(task.config.arena_half_size, self.size, top=self.caption_height)
        self._history.append(arena.pixels(np.concatenate([task.agent_pos[env], task.opp_pos[env]])))
        image = Image.new("RGB", (self.size, self.height), _BAND)
        draw = ImageDraw.Draw(image)
        _draw_state(draw, arena, task, env, np.stack(self._history))
        roles = _ROLES.get(task_name(task), _GENERIC)
        self._draw_caption(draw, task, env, roles, status)
        self._draw_legend(draw, roles, base=getattr(task.config, "base_radius", None) is not None)
        # A hairline at the right edge of the bands keeps the captions of panels put side by side apart.
        edge = self.size - 1
        draw.line((edge, 0, edge, self.caption_height), fill=_DIVIDER)
        draw.line((edge, self.caption_height + self.size, edge, self.height), fill=_DIVIDER)
        return np.asarray(image)

    def _draw_caption(self, draw: ImageDraw.ImageDraw, task, env: int, roles: _Roles, status: Status | None) -> None:
        cfg, pad, fonts = task.config, self._pad, self._fonts
        right = self.size - pad
        if status is not None:
            words = {"success": f"all {roles.removed}", "failure": "base reached", "timeout": "step limit"}[status]
            right -= draw.textlength(words, font=fonts["title"])
            draw.text((right, pad), words, fill=_STATUS_COLOUR[status], font=fonts["title"])
            right -= 2 * pad
        draw.text((pad, pad), _fit(draw, self.label, fonts["title"], right - pad), fill=_TEXT, font=fonts["title"])
        line = (f"{task_name(task)} {cfg.n_agents}v{cfg.n_opponents}  ·  step {int(task.t[env])}/{cfg.max_cycles}"
                f"  ·  {roles.opponents} left {int(task.alive[env].sum())}/{cfg.n_opponents}")
        draw.text((pad, round(34 * self.unit)), line, fill=_TEXT, font=fonts["body"])
        if self.note:
            draw.text((pad, round(56 * self.unit)), _fit(draw, self.note, fonts["note"], self.size - 2 * pad),
                      fill=_MUTED, font=fonts["note"])

    def _draw_legend(self, draw: ImageDraw.ImageDraw, roles: _Roles, base: bool) -> None:
        unit, font = self.unit, self._fonts["body"]
        items = [("agent", roles.agent), ("opponent", roles.opponent), ("removed", roles.removed)]
        if base:
            items.append(("base", "base"))
        items.append(("trail", f"last {self._history.maxlen} steps"))
        glyph, gap = 7 * unit, 4 * unit
        widths = [2 * glyph + gap + draw.textlength(text, font=font) for _, text in items]
        # Spread the items over the width, as far apart as they fit.
        space = max(0.0, (self.size - 2 * self._pad - sum(widths)) / max(len(items) - 1, 1))
        cy = self.caption_height + self.size + self.legend_height / 2
        # Centre every label on one line of the font, not on its own ink (which would lift "prey" above "predator").
        _, top, _, bottom = draw.textbbox((0, 0), "Hg", font=font)
        x = self._pad
        for (kind, text), width in zip(items, widths):
            _legend_glyph(draw, kind, (x + glyph, cy), glyph, unit)
            draw.text((x + 2 * glyph + gap, cy - (top + bottom) / 2), text, fill=_TEXT, font=font)
            x += width + min(space, 24 * unit)


def _legend_glyph(draw: ImageDraw.ImageDraw, kind: str, centre: tuple[float, float], r: float, unit: float) -> None:
    if kind == "agent":
        _disc(draw, centre, r, _AGENT, _AGENT_EDGE)
    elif kind == "opponent":
        _disc(draw, centre, r * 0.7, _OPPONENT, _OPPONENT_EDGE)
    elif kind == "removed":
        _cross(draw, centre, r * 0.8, _fade(_OPPONENT, _REMOVED_FADE, _BAND), max(2, round(3 * unit)))
    elif kind == "base":
        _disc(draw, centre, r, _BASE, _BASE_EDGE, max(1, round(2 * unit)))
    else:
        x, y = centre
        draw.line((x - r, y, x + r, y), fill=tuple(_fade(_AGENT, _TRAIL_FADE[1], _BAND)), width=max(2, round(4 * unit)))


def _fit(draw: ImageDraw.ImageDraw, text: str, font, width: float) -> str:
    """``text``, cut and ended with ``...`` where it is wider than ``width`` pixels."""
    if draw.textlength(text, font=font) <= width:
        return text
    while text and draw.textlength(text + "...", font=font) > width:
        text = text[:-1]
    return text + "..."
