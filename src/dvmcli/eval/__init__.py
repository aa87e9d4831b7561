"""Scoring dvm honestly (`dvm eval`): metrics, datasets (pairs, BOP, multi-view), reports."""

from dvmcli.eval.metrics import box_iou, rotation_error_deg, score, summarise

__all__ = ["box_iou", "rotation_error_deg", "score", "summarise"]
