"""The detector's vocabulary: LVIS v1 by default (the paper's choice), or a file of your own.

``lvis_v1_names.txt`` ships with this package: the 1203 LVIS v1 category
names in category-id order (id 1 = line 1), taken from the ``name`` field of
LVIS v1's categories as detectron2 lists them
(``detectron2/data/datasets/lvis_v1_categories.py``; the same order as
mmdetection's ``LVISV1Dataset.CLASSES``). The one change: LVIS joins words
with ``_`` (``microwave_oven``), here they are spaces, because the names are
read by text encoders (CLIP prompts, Sentence-BERT) and "microwave oven" is
how people write it. Everything else is kept as LVIS has it: the
parenthesised senses that tell homonyms apart (``bow (weapon)``, ``bow
(decorative ribbons)``), capitals of proper names (``Band Aid``, ``iPod``),
hyphens, and LVIS's one odd name ``monitor (computer equipment) computer
monitor``.

A custom vocabulary file (``--vocabulary FILE``) is UTF-8 text, one class
name per line; blank lines and lines starting with ``#`` are ignored. A line
may give that class its own score threshold after a tab
(``microwave oven<TAB>0.3``); other classes use ``score_threshold``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from common.messages import MAX_LABEL_CHARS

LVIS_V1_FILE = "lvis_v1_names.txt"
LVIS_V1_COUNT = 1203
#: More classes than this is a mistake (a wrong file), not a vocabulary.
MAX_CLASSES = 100_000


class VocabularyError(ValueError):
    """A vocabulary file that cannot be used; the message names the file and line."""


@dataclass(frozen=True)
class Vocabulary:
    """Class names in detector order, with optional per-class score thresholds."""

    names: tuple[str, ...]
    #: Per-class threshold, or None where the class uses the global ``score_threshold``.
    thresholds: tuple[float | None, ...]
    #: Where it came from (a path, or ``LVIS v1``), for logs.
    source: str

    def __len__(self) -> int:
        return len(self.names)

    def score_thresholds(self, default: float) -> list[float]:
        """The threshold of every class, ``default`` where the file gave none."""
        return [default if t is None else t for t in self.thresholds]


def parse_vocabulary(text: str, source: str) -> Vocabulary:
    """Parse the vocabulary file format (see the module docstring)."""
    names: list[str] = []
    thresholds: list[float | None] = []
    seen: dict[str, int] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, tab, rest = raw.partition("\t")
        name = " ".join(name.split())  # one space between words, none around
        where = f"{source}:{lineno}"
        if not name:
            raise VocabularyError(f"{where}: empty class name")
        if len(name) > MAX_LABEL_CHARS:
            raise VocabularyError(f"{where}: class name of {len(name)} characters, at most {MAX_LABEL_CHARS}")
        if name in seen:
            raise VocabularyError(f"{where}: {name!r} repeats line {seen[name]}")
        threshold = None
        if tab:
            try:
                threshold = float(rest.strip())
            except ValueError:
                raise VocabularyError(f"{where}: threshold {rest.strip()!r} is not a number") from None
            if not (math.isfinite(threshold) and 0.0 <= threshold <= 1.0):
                raise VocabularyError(f"{where}: threshold {threshold} outside [0, 1]")
        seen[name] = lineno
        names.append(name)
        thresholds.append(threshold)
    if not names:
        raise VocabularyError(f"{source}: no class names")
    if len(names) > MAX_CLASSES:
        raise VocabularyError(f"{source}: {len(names)} classes, at most {MAX_CLASSES}")
    return Vocabulary(tuple(names), tuple(thresholds), source)


def lvis_v1() -> Vocabulary:
    """The 1203 LVIS v1 names shipped with this package."""
    text = resources.files("services.detic").joinpath(LVIS_V1_FILE).read_text(encoding="utf-8")
    vocab = parse_vocabulary(text, "LVIS v1")
    if len(vocab) != LVIS_V1_COUNT:  # a damaged install, not a user error
        raise VocabularyError(f"{LVIS_V1_FILE}: {len(vocab)} names, expected {LVIS_V1_COUNT}")
    return vocab


def load_vocabulary(path: str = "") -> Vocabulary:
    """``path``'s vocabulary, or LVIS v1 when ``path`` is empty."""
    if not path:
        return lvis_v1()
    file = Path(path).expanduser()
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise VocabularyError(f"vocabulary {file}: cannot read it ({exc})") from None
    return parse_vocabulary(text, str(file))

