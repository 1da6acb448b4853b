"""Landmark kinds: a colour x shape catalogue, and the landmark record.

Every landmark is a named object ("red pillar", "blue door", ...) drawn as an
upright sprite made of at most two parts. A part is a vertical slab between
two heights whose half-width varies linearly with height (a trapezoid:
pillar, box, cone, door, sign) or follows an ellipse (ball). All sizes are in
metres, so the renderer draws them at their true scale and distance.

Example:
    >>> len(SHAPES) >= 6 and len(COLOURS) >= 6
    True
    >>> Landmark(x=1.5, y=2.5, shape="pillar", colour="red").name
    'red pillar'
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Landmark colours, RGB uint8, chosen to stand out from walls and floors.
COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (210, 35, 35),
    "green": (40, 185, 60),
    "blue": (40, 80, 225),
    "yellow": (240, 210, 30),
    "purple": (150, 55, 195),
    "orange": (245, 130, 20),
    "white": (240, 240, 240),
    "cyan": (30, 200, 215),
}

#: Colour of parts that are not the landmark's own colour (frames, poles).
_GREY = (95, 95, 100)
_DARK = (45, 40, 40)
_STRIPE = (250, 250, 250)


@dataclass(frozen=True)
class SpritePart:
    """One part of a landmark sprite (metres; heights above the floor)."""

    z0: float
    """Bottom height of the part."""
    z1: float
    """Top height of the part."""
    w0: float
    """Half-width at the bottom."""
    w1: float
    """Half-width at the top."""
    round: bool = False
    """If True the half-width follows an ellipse between z0 and z1 (scaled by w0)."""
    colour: tuple[int, int, int] | None = None
    """Fixed RGB colour; None means the landmark's own colour."""


#: Shapes, each a list of parts; the first part is drawn on top of the second.
SHAPES: dict[str, tuple[SpritePart, ...]] = {
    "pillar": (SpritePart(0.0, 1.7, 0.14, 0.14),),
    "box": (
        SpritePart(0.47, 0.55, 0.33, 0.33, colour=_DARK),
        SpritePart(0.0, 0.55, 0.32, 0.32),
    ),
    "cone": (
        SpritePart(0.32, 0.44, 0.21, 0.18, colour=_STRIPE),
        SpritePart(0.0, 0.9, 0.30, 0.02),
    ),
    "ball": (SpritePart(0.0, 0.6, 0.30, 0.30, round=True),),
    "door": (
        SpritePart(0.0, 1.40, 0.34, 0.34),
        SpritePart(0.0, 1.52, 0.44, 0.44, colour=_DARK),
    ),
    "sign": (
        SpritePart(0.8, 1.25, 0.36, 0.36),
        SpritePart(0.0, 0.8, 0.035, 0.035, colour=_GREY),
    ),
}

#: Parts per landmark in the renderer's arrays (shapes with fewer parts are padded).
MAX_PARTS = max(len(p) for p in SHAPES.values())


@dataclass(frozen=True)
class Landmark:
    """A landmark placed in a world.

    Attributes:
        x: position (m).
        y: position (m).
        shape: a key of :data:`SHAPES`.
        colour: a key of :data:`COLOURS`.
    """

    x: float
    y: float
    shape: str
    colour: str

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(
                f"landmark shape: expected one of {sorted(SHAPES)}, found {self.shape!r}"
            )
        if self.colour not in COLOURS:
            raise ValueError(
                f"landmark colour: expected one of {sorted(COLOURS)}, found {self.colour!r}"
            )

    @property
    def name(self) -> str:
        """How instructions refer to it, e.g. ``"red pillar"``."""
        return f"{self.colour} {self.shape}"

    @property
    def radius(self) -> float:
        """Collision radius (m): the widest part's half-width."""
        return float(max(max(p.w0, p.w1) for p in SHAPES[self.shape]))

    def to_dict(self) -> dict:
        """JSON form, as stored in episode metadata."""
        return {
            "name": self.name,
            "shape": self.shape,
            "colour": self.colour,
            "x": self.x,
            "y": self.y,
            "radius": self.radius,
        }


def sprite_table(landmarks: tuple[Landmark, ...] | list[Landmark]) -> dict[str, np.ndarray]:
    """Per-part arrays for the renderer, each of shape (L, MAX_PARTS) (colour: (L, MAX_PARTS, 3)).

    Padding parts have ``z1 == z0`` so they never cover a pixel.
    """
    n = len(landmarks)
    tab = {
        "z0": np.zeros((n, MAX_PARTS), np.float32),
        "z1": np.zeros((n, MAX_PARTS), np.float32),
        "w0": np.zeros((n, MAX_PARTS), np.float32),
        "w1": np.zeros((n, MAX_PARTS), np.float32),
        "round": np.zeros((n, MAX_PARTS), bool),
        "colour": np.zeros((n, MAX_PARTS, 3), np.float32),
    }
    for i, lm in enumerate(landmarks):
        for j, part in enumerate(SHAPES[lm.shape]):
            tab["z0"][i, j], tab["z1"][i, j] = part.z0, part.z1
            tab["w0"][i, j], tab["w1"][i, j] = part.w0, part.w1
            tab["round"][i, j] = part.round
            tab["colour"][i, j] = part.colour if part.colour is not None else COLOURS[lm.colour]
    return tab
