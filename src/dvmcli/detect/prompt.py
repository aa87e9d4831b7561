"""What the lite detector reads from a text prompt: colour names, and what it cannot ground.

Colours come from matplotlib's named-colour tables (148 CSS4 names, 949 XKCD
survey names such as "light blue" or "burnt orange"), matched longest name
first, so "dark red mug" grounds "dark red" and leaves "mug". Words the lite
detector cannot ground (nouns, materials) are returned so the caller can say
so in ``warnings``; the reference's features rank the proposals for them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

__all__ = ["ParsedPrompt", "colour_likelihood", "colour_table", "parse_prompt"]

# Words that carry no appearance: nothing to ground and nothing to warn about.
FILLER = frozenset(
    "a an the of with and or in on at to for from this that my its object objects thing item one "
    "some shaped coloured colored".split()
)
# Shape words `dvm synth` puts in its prompts; the lite detector does not read shape.
SHAPE = frozenset("elongated flat compact round small large big tall long".split())
MAX_NAME_WORDS = 3  # the longest XKCD names have three words ("light grey green")


@dataclass(frozen=True)
class ParsedPrompt:
    """A prompt split into what the lite detector can and cannot use."""

    text: str  # the prompt as given ("" for none)
    colours: tuple[tuple[str, tuple[float, float, float]], ...]  # (name, RGB in [0, 1]) in prompt order
    ungrounded: tuple[str, ...]  # words neither a colour nor filler, in prompt order

    @property
    def has_colour(self) -> bool:
        return bool(self.colours)


@lru_cache(maxsize=1)
def colour_table() -> dict[str, tuple[float, float, float]]:
    """Colour name (lower case, words separated by one space) -> RGB in [0, 1].

    CSS4 names, then XKCD's over them: CSS4's "green" is the web's dark green,
    and people saying "green" mean XKCD's, so XKCD wins for a name in both.
    """
    from matplotlib import colors as mc

    table: dict[str, tuple[float, float, float]] = {}
    for name, hexa in mc.CSS4_COLORS.items():
        table[name.lower()] = mc.to_rgb(hexa)
    for name, hexa in mc.XKCD_COLORS.items():
        table[name.removeprefix("xkcd:").lower().replace("/", " ")] = mc.to_rgb(hexa)
    table["gray"] = table["grey"]
    return table


def parse_prompt(text: str | None) -> ParsedPrompt:
    """Colours (longest table name first) and ungrounded words of ``text``."""
    text = (text or "").strip()
    words = re.findall(r"[a-z]+", text.lower())
    table = colour_table()
    colours, ungrounded = [], []
    i = 0
    while i < len(words):
        for n in range(min(MAX_NAME_WORDS, len(words) - i), 0, -1):
            name = " ".join(words[i : i + n])
            # One-word hits must be real colour words, not XKCD oddities ("dust", "tea", "mud").
            if name in table and (n > 1 or name in _single_word_colours()):
                colours.append((name, table[name]))
                i += n
                break
        else:
            if words[i] not in FILLER and words[i] not in SHAPE:
                ungrounded.append(words[i])
            i += 1
    return ParsedPrompt(text, tuple(colours), tuple(ungrounded))


@lru_cache(maxsize=1)
def _single_word_colours() -> frozenset[str]:
    """One-word names from the CSS4 table plus XKCD's basic colour terms."""
    from matplotlib import colors as mc

    basic = "red green blue yellow orange purple pink brown white grey gray black cyan magenta violet"
    basic += " beige maroon navy teal olive lime turquoise lavender gold silver tan cream indigo"
    return frozenset(n.lower() for n in mc.CSS4_COLORS) | frozenset(basic.split())


def colour_likelihood(image: np.ndarray, rgb: tuple[float, float, float], sigma: float = 22.0) -> np.ndarray:
    """How close each pixel is to a named colour, ``(H, W)`` float32 in [0, 1].

    ``image`` ``(H, W, 3)`` uint8 RGB. A Gaussian of the CIE Lab distance with
    lightness down-weighted by half, since shading changes lightness far more
    than hue; ``sigma`` in Lab units.
    """
    lab = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
    ref = cv2.cvtColor(np.asarray(rgb, np.float32).reshape(1, 1, 3), cv2.COLOR_RGB2LAB)[0, 0]
    d = lab - ref
    d2 = 0.25 * d[..., 0] ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2
    return np.exp(-d2 / (2 * sigma**2)).astype(np.float32)
