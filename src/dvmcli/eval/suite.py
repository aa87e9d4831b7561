"""The validation suite: many sets scored in one report, and one report compared with another.

A *set* is a folder with ``pairs.jsonl`` and ``gt.jsonl`` (the contract's pairs file and its
truth: a real multi-view set, or a ``dvm synth`` split). A suite is every set under the folders
given (a folder that is itself a set counts as one). The report keeps, per set, the summary
(mean, median, Acc@15 / Acc@30, the identity's, the rotation stage's median time, errors by
true angle), how well the confidence tells good answers from bad ones, and every pair's error,
stage and confidence, so that a later report can be compared pair by pair
(:func:`compare_reports`): the change in mean and median, a paired Wilcoxon test, and the pairs
that *flipped* (an answer became the identity, or the identity an answer).

Angles are degrees throughout.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from dvmcli.errors import InputError
from dvmcli.eval.metrics import ANGLE_BIN_NAMES, auroc, by_angle, rotation_error_deg, summarise

__all__ = ["SuiteSet", "compare_reports", "find_sets", "markdown_table", "score_set", "summary_rows"]

GOOD_DEG, BAD_DEG = 15.0, 30.0  # the confidence's AUROC tells errors under GOOD from errors over BAD
CHANGED_DEG = 1.0  # a pair is worse / better than the baseline by more than this


class SuiteSet:
    """One set of the suite: ``name`` (its folder's name), ``pairs`` and ``gt`` files."""

    def __init__(self, name: str, folder: Path) -> None:
        self.name, self.folder = name, folder
        self.pairs, self.gt = folder / "pairs.jsonl", folder / "gt.jsonl"

    def rows(self, limit: int | None = None) -> tuple[list[dict], list[dict]]:
        """The pairs (first ``limit``) and their ground truths."""
        from dvmcli.eval.datasets import load_gt

        rows = [json.loads(x) for x in self.pairs.read_text().splitlines() if x.strip()]
        if limit:
            rows = rows[:limit]
        keep = {str(r.get("id")) for r in rows}
        return rows, [g for g in load_gt(self.gt) if str(g["id"]) in keep]


def _is_set(folder: Path) -> bool:
    return (folder / "pairs.jsonl").is_file() and (folder / "gt.jsonl").is_file()


def find_sets(folders: Iterable[Path]) -> list[SuiteSet]:
    """Every set in ``folders``, in their order (the subfolders of each sorted by name).

    Raises InputError for a missing folder, one with no set in it, or two sets of one name.
    """
    out: list[SuiteSet] = []
    for folder in folders:
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError(f"suite folder not found: {folder}")
        found = (
            [folder] if _is_set(folder) else sorted(p for p in folder.iterdir() if p.is_dir() and _is_set(p))
        )
        if not found:
            raise InputError(f"no set in {folder}: a set is a folder with pairs.jsonl and gt.jsonl")
        out += [SuiteSet(p.resolve().name, p.resolve()) for p in found]
    names = [s.name for s in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"two suite sets share the name {dup[0]!r}: rename one folder")
    return out


def stage_of(result: dict) -> str:
    """What produced a result's rotation: its ``rotation.stage``, else (older results) the fused
    backend's ``model.rotation_source``, else the backend's name."""
    stage = result.get("rotation", {}).get("stage")
    return str(
        stage or result.get("model", {}).get("rotation_source") or result.get("model", {}).get("rotation")
    )


def _calibration(pairs: list[dict]) -> dict:
    """AUROC of the confidence for error < GOOD against error > BAD, and the error of the pairs
    that got an answer (anything but the identity) beside the identity's on the same pairs."""
    graded = [p for p in pairs if p["error_deg"] < GOOD_DEG or p["error_deg"] > BAD_DEG]
    answered = [p for p in pairs if p["stage"] != "identity"]
    return {
        "auroc_good_vs_bad": auroc(
            [p["confidence"] for p in graded], [p["error_deg"] < GOOD_DEG for p in graded]
        ),
        "answered": summarise(p["error_deg"] for p in answered),
        "answered_identity": summarise(p["angle_deg"] for p in answered),
    }


def score_set(name: str, results: list[dict], gts: list[dict]) -> dict:
    """One set's part of the suite report (``results`` matched to ``gts`` by ``id``); a pair
    without a successful result is a failure, scored nowhere but in ``failures``."""
    by_id = {str(r.get("id")): r for r in results}
    pairs, failed, times = [], [], []
    for g in gts:
        r = by_id.get(str(g["id"]))
        if r is None or r.get("error"):
            failed.append({"id": str(g["id"]), "error": (r or {}).get("error", "no result")})
            continue
        R_gt = np.asarray(g["R_delta"], float)
        pairs.append({
            "id": str(g["id"]),
            "angle_deg": rotation_error_deg(np.eye(3), R_gt),
            "error_deg": rotation_error_deg(r["rotation"]["matrix"], R_gt),
            "stage": stage_of(r),
            "confidence": float(r.get("confidence", 0.0)),
        })  # fmt: skip
        if r.get("timings_ms", {}).get("rotation"):
            times.append(float(r["timings_ms"]["rotation"]))
    return {
        "name": name,
        "pairs": len(gts),
        "failures": len(failed),
        "failed_ids": failed[:50],
        "method": summarise(p["error_deg"] for p in pairs),
        "identity": summarise(p["angle_deg"] for p in pairs),
        "rotation_ms_median": float(np.median(times)) if times else None,
        "by_true_angle": by_angle([(p["angle_deg"], p["error_deg"]) for p in pairs]),
        "calibration": _calibration(pairs),
        "stages": {s: sum(p["stage"] == s for p in pairs) for s in sorted({p["stage"] for p in pairs})},
        "per_pair": pairs,
    }


SAME_DEG = 1e-3  # errors closer than this are the same answer (reports round them)


def _wilcoxon(a: np.ndarray, b: np.ndarray) -> float | None:
    """Two-sided p of a paired Wilcoxon signed-rank test on the pairs whose error changed by
    more than :data:`SAME_DEG` (1.0 where none did)."""
    from scipy.stats import wilcoxon

    if len(a) == 0:
        return None
    d = b - a
    d = d[np.abs(d) > SAME_DEG]
    if len(d) == 0:
        return 1.0
    return float(wilcoxon(d).pvalue)


def _flip(before: dict, after: dict) -> dict:
    keep = ("error_deg", "stage", "confidence")
    return {"id": after["id"], "angle_deg": after["angle_deg"],
            "before": {k: before[k] for k in keep}, "after": {k: after[k] for k in keep}}  # fmt: skip


def compare_sets(cur: dict, base: dict) -> dict:
    """``cur`` against ``base`` (two :func:`score_set` parts of one set), on the pairs both scored."""
    old = {p["id"]: p for p in base["per_pair"]}
    both = [(old[p["id"]], p) for p in cur["per_pair"] if p["id"] in old]
    a = np.array([o["error_deg"] for o, _ in both])
    b = np.array([n["error_deg"] for _, n in both])
    m_old, m_new = summarise(a), summarise(b)
    flips = [_flip(o, n) for o, n in both if (o["stage"] == "identity") != (n["stage"] == "identity")]
    return {
        "pairs": len(both),
        "baseline": {k: m_old[k] for k in ("mean_deg", "median_deg")},
        "delta_mean_deg": None if not both else m_new["mean_deg"] - m_old["mean_deg"],
        "delta_median_deg": None if not both else m_new["median_deg"] - m_old["median_deg"],
        "wilcoxon_p": _wilcoxon(a, b),
        "worse": int((b > a + CHANGED_DEG).sum()),
        "better": int((b < a - CHANGED_DEG).sum()),
        "to_identity": [f for f in flips if f["after"]["stage"] == "identity"],
        "from_identity": [f for f in flips if f["before"]["stage"] == "identity"],
    }


def compare_reports(report: dict, baseline: dict) -> dict:
    """Per set of ``report`` that ``baseline`` also has: :func:`compare_sets`."""
    base = {s["name"]: s for s in baseline.get("sets", ())}
    if not base:
        raise InputError("the baseline is not a suite report (no 'sets'): make it with dvm eval --suite")
    return {s["name"]: compare_sets(s, base[s["name"]]) for s in report["sets"] if s["name"] in base}


def run_suite(
    estimator, sets: list[SuiteSet], limit: int | None, results_dir: Path | None, save_dir: Path | None,
    progress: Callable[[str, int], Callable[[], None]] | None = None,
) -> list[dict]:  # fmt: skip
    """Score every set: the estimator's results, or those saved in ``results_dir/<set>.jsonl``.

    ``progress(set name, pairs)`` returns the per-pair tick of that set. Results are written to
    ``save_dir/<set>.jsonl`` as each set finishes.
    """
    from dvmcli.eval.report import run_pairs
    from dvmcli.io.results import atomic_write_text, dumps, load_results

    out = []
    for s in sets:
        rows, gts = s.rows(limit)
        if results_dir is not None:
            path = results_dir / f"{s.name}.jsonl"
            if not path.is_file():
                raise InputError(f"no results for set {s.name!r}: {path} not found")
            res = load_results(path)
        else:
            res = run_pairs(estimator, rows, s.folder, progress(s.name, len(rows)) if progress else None)
        if save_dir is not None:
            save_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_text(save_dir / f"{s.name}.jsonl", "".join(dumps(r) + "\n" for r in res))
        part = score_set(s.name, res, gts)
        part["source"] = str(s.folder)
        out.append(part)
    return out


def _f(v, fmt=".1f") -> str:
    return "-" if v is None else f"{v:{fmt}}"


COLUMNS = ("set", "pairs", "mean", "median", "acc@15", "acc@30", "identity mean", "rot ms")


def summary_rows(report: dict) -> tuple[list[str], list[list[str]]]:
    """The suite table: a row a set, each angle bin as ``mean / identity's mean (pairs)``."""
    head = [*COLUMNS, *(f"{b} deg" for b in ANGLE_BIN_NAMES)]
    rows = []
    for s in report["sets"]:
        m, i = s["method"], s["identity"]
        bins = [
            "-" if b not in s["by_true_angle"] else
            "{mean_deg:.1f} / {identity_mean_deg:.1f} ({n})".format(**s["by_true_angle"][b])
            for b in ANGLE_BIN_NAMES
        ]  # fmt: skip
        rows.append([s["name"], str(m["n"]) + (f" ({s['failures']} failed)" if s["failures"] else ""),
                     _f(m["mean_deg"]), _f(m["median_deg"]), _f(m["acc15"], ".2f"), _f(m["acc30"], ".2f"),
                     _f(i["mean_deg"]), _f(s["rotation_ms_median"], ".0f"), *bins])  # fmt: skip
    return head, rows


def comparison_rows(comparison: dict) -> tuple[list[str], list[list[str]]]:
    """Per set: the baseline's mean / median, the change, Wilcoxon p, worse / better, flips."""
    head = ["set", "pairs", "baseline mean / median", "d mean", "d median", "Wilcoxon p",
            f"worse / better by > {CHANGED_DEG:g}", "to identity", "from identity"]  # fmt: skip
    rows = []
    for name, c in comparison.items():
        b = c["baseline"]
        rows.append([name, str(c["pairs"]), f"{_f(b['mean_deg'])} / {_f(b['median_deg'])}",
                     _f(c["delta_mean_deg"], "+.2f"), _f(c["delta_median_deg"], "+.2f"),
                     _f(c["wilcoxon_p"], ".3f"), f"{c['worse']} / {c['better']}",
                     str(len(c["to_identity"])), str(len(c["from_identity"]))])  # fmt: skip
    return head, rows


def calibration_rows(report: dict) -> tuple[list[str], list[list[str]]]:
    """Per set: the confidence's AUROC and the error of the answered pairs beside the identity's."""
    head = ["set", f"AUROC conf (< {GOOD_DEG:g} vs > {BAD_DEG:g} deg)", "answered",
            "answered mean / median", "identity on them"]  # fmt: skip
    rows = []
    for s in report["sets"]:
        c = s["calibration"]
        a, i = c["answered"], c["answered_identity"]
        rows.append([s["name"], _f(c["auroc_good_vs_bad"], ".3f"), f"{a['n']} of {s['method']['n']}",
                     f"{_f(a['mean_deg'])} / {_f(a['median_deg'])}", _f(i["mean_deg"])])  # fmt: skip
    return head, rows


def markdown_table(head: list[str], rows: list[list[str]]) -> str:
    """A GitHub-flavoured markdown table."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows]) + "\n"


def flips_markdown(comparison: dict) -> str:
    """The flipped pairs of a comparison, a line each."""
    out = []
    for name, c in comparison.items():
        for kind in ("to_identity", "from_identity"):
            for f in c[kind]:
                b, a = f["before"], f["after"]
                out.append(f"- {name} `{f['id']}` ({f['angle_deg']:.1f} deg apart): {b['stage']} "
                           f"{b['error_deg']:.1f} deg at {b['confidence']:.2f} -> {a['stage']} "
                           f"{a['error_deg']:.1f} deg at {a['confidence']:.2f}")  # fmt: skip
    return "\n".join(out) + ("\n" if out else "")
