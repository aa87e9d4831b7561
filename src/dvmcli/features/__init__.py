"""Local image features and their matchers: the stage that rotation and detection build on.

An extractor is called as ``extractor(image)`` with ``image`` ``(H, W, 3)``
uint8 RGB and returns :class:`Features`; ``extractor.dense(image)`` returns a
:class:`DenseFeatures` descriptor map. A matcher is called as
``matcher(f0, f1)`` and returns :class:`Matches`. Keypoints are ``(x, y)``
pixels with the origin at the top-left corner of the top-left pixel (the
contract's convention; kornia's pixel centres are at integer coordinates, so
the backends add 0.5).

Backends are named in two registries, :data:`EXTRACTORS` and
:data:`MATCHERS`; pretrained weights come from PyPI wheels
(:mod:`dvmcli.features.sources`). This package imports neither
``dvmcli.rotation`` nor ``dvmcli.detect``.
"""

from __future__ import annotations

from dvmcli.features.base import (
    EXTRACTORS,
    MATCHERS,
    PRECISIONS,
    DenseFeatures,
    Extractor,
    Features,
    Matcher,
    Matches,
    autocast,
    compute_dtype,
)

__all__ = [
    "EXTRACTORS",
    "MATCHERS",
    "PRECISIONS",
    "DenseFeatures",
    "Extractor",
    "Features",
    "Matcher",
    "Matches",
    "autocast",
    "compute_dtype",
    "default_matcher",
    "get_extractor",
    "get_matcher",
    "register_builtin_backends",
    "weight_files",
]


# The matcher each extractor is paired with when none is named: the LightGlue
# weights that were trained on that extractor's descriptors, else mutual NN.
_DEFAULT_MATCHER = {
    "xfeat": "lighterglue",
    "aliked-n16": "lightglue",
    "aliked-n16rot": "mnn",
    "aliked-t16": "mnn",
    "disk": "lightglue",
    "sift": "mnn",
}


def register_builtin_backends() -> None:
    """Import the built-in backends so that they register themselves."""
    from dvmcli.features import extractors, matchers  # noqa: F401


def get_extractor(name: str, **kwargs) -> Extractor:
    """Build the extractor ``name`` (ValueError lists the valid names)."""
    register_builtin_backends()
    return EXTRACTORS.create(name, **kwargs)


def default_matcher(extractor: str) -> str:
    """The matcher used with ``extractor`` when none is named."""
    register_builtin_backends()
    EXTRACTORS.get(extractor)  # ValueError for unknown names
    return _DEFAULT_MATCHER.get(extractor, "mnn")


def weight_files(extractor: str, matcher: str) -> tuple[str, ...]:
    """The weight files (``sources.WEIGHT_FILES`` names) that ``extractor`` with ``matcher``
    loads, known without building either (their ``sources`` attributes, joined)."""
    from dvmcli.features.matchers import lightglue_checkpoint
    from dvmcli.features.sources import WEIGHT_FILES

    return ((extractor,) if extractor in WEIGHT_FILES else ()) + lightglue_checkpoint(matcher, extractor)


def get_matcher(name: str, extractor: str, **kwargs) -> Matcher:
    """Build matcher ``name`` for descriptors of ``extractor``.

    Raises:
        ValueError: an unknown name, or a matcher whose weights were trained on
            another extractor's descriptors (the message names the valid pairs).
    """
    register_builtin_backends()
    factory = MATCHERS.get(name)
    return factory(extractor=extractor, **kwargs)
