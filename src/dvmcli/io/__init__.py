"""Reading images, intrinsics and pairs files; writing results."""

from dvmcli.io.images import load_image
from dvmcli.io.intrinsics import default_K, parse_K
from dvmcli.io.pairs import PairSpec, read_pairs
from dvmcli.io.results import load_results, result_schema, validate_result

__all__ = [
    "PairSpec",
    "default_K",
    "load_image",
    "load_results",
    "parse_K",
    "read_pairs",
    "result_schema",
    "validate_result",
]
