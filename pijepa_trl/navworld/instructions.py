"""CAST-like instruction language: paraphrases per behaviour, and parsing them back.

Example:
    >>> import numpy as np
    >>> texts = paraphrases("towards_landmark", "red pillar", rng=np.random.default_rng(0), count=2)
    >>> len(texts), all("red pillar" in t for t in texts)
    (2, True)
    >>> parse_instruction("go to the blue door")
    ('towards_landmark', 'blue door')
"""

from __future__ import annotations

import re

import numpy as np

#: Behaviour class names, as stored in episode metadata ``behaviour``.
BEHAVIOURS = (
    "forward",
    "turn_left",
    "turn_right",
    "adjust_left",
    "adjust_right",
    "stop",
    "towards_landmark",
    "follow_wall_left",
    "follow_wall_right",
)
#: Behaviours that refer to a landmark (``{landmark}`` in their templates).
LANDMARK_BEHAVIOURS = ("towards_landmark",)

TEMPLATES: dict[str, tuple[str, ...]] = {
    "forward": (
        "go forward",
        "move forward",
        "go straight",
        "keep going straight ahead",
        "drive straight forward",
        "head straight on",
    ),
    "turn_left": ("turn left", "take a left turn", "make a left", "turn to the left", "go left"),
    "turn_right": (
        "turn right",
        "take a right turn",
        "make a right",
        "turn to the right",
        "go right",
    ),
    "adjust_left": (
        "adjust left",
        "veer slightly left",
        "bear left a little",
        "drift to the left",
        "steer a bit to the left",
    ),
    "adjust_right": (
        "adjust right",
        "veer slightly right",
        "bear right a little",
        "drift to the right",
        "steer a bit to the right",
    ),
    "stop": ("stop", "stop here", "halt", "stay where you are", "do not move"),
    "towards_landmark": (
        "move towards the {landmark}",
        "go to the {landmark}",
        "head for the {landmark}",
        "approach the {landmark}",
        "drive up to the {landmark}",
    ),
    "follow_wall_left": (
        "follow the wall on your left",
        "keep the wall on your left",
        "go along the wall on the left",
        "hug the left wall",
    ),
    "follow_wall_right": (
        "follow the wall on your right",
        "keep the wall on your right",
        "go along the wall on the right",
        "hug the right wall",
    ),
}


def paraphrases(
    behaviour: str,
    landmark: str | None = None,
    *,
    rng: np.random.Generator | None = None,
    count: int = 3,
) -> list[str]:
    """``count`` distinct paraphrases of ``behaviour`` (in random order when ``rng`` is given)."""
    if behaviour not in TEMPLATES:
        raise ValueError(f"behaviour: expected one of {BEHAVIOURS}, found {behaviour!r}")
    if behaviour in LANDMARK_BEHAVIOURS and not landmark:
        raise ValueError(f"behaviour {behaviour!r} needs a landmark name, found {landmark!r}")
    templates = list(TEMPLATES[behaviour])
    if rng is not None:
        templates = [templates[i] for i in rng.permutation(len(templates))]
    count = min(count, len(templates))
    if count < 1:
        raise ValueError(f"count: expected >= 1, found {count}")
    return [t.format(landmark=landmark) for t in templates[:count]]


def _pattern(template: str) -> re.Pattern:
    return re.compile(
        "^" + re.escape(template).replace(re.escape("{landmark}"), "(?P<lm>[a-z]+ [a-z]+)") + "$"
    )


_PATTERNS = [(b, _pattern(t)) for b, ts in TEMPLATES.items() for t in ts]


def parse_instruction(text: str) -> tuple[str, str | None]:
    """(behaviour, landmark name or None) of an instruction produced by :func:`paraphrases`."""
    clean = " ".join(text.lower().strip().rstrip(".!").split())
    for behaviour, pat in _PATTERNS:
        m = pat.match(clean)
        if m:
            return behaviour, m.groupdict().get("lm")
    raise ValueError(f"not a NavWorld instruction: {text!r}")
