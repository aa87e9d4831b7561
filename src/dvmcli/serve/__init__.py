"""`dvm serve`: the estimator as a warm local web service (:mod:`dvmcli.serve.app`)."""

from __future__ import annotations

import json
import os

__all__ = ["CONFIG_ENV", "TOKEN_ENV", "worker_app"]

CONFIG_ENV = "DVM_SERVE_CONFIG"  # JSON of the estimator's and the service's settings, for worker processes
TOKEN_ENV = "DVM_TOKEN"  # the bearer token, where --token is not given


def worker_app():
    """The app of one uvicorn worker process (``--workers N``): the settings come from
    :data:`CONFIG_ENV`, set by `dvm serve` before it starts the workers."""
    from dvmcli.api import Estimator
    from dvmcli.config import EstimatorConfig
    from dvmcli.runtime import tune_allocator
    from dvmcli.serve.app import ServeConfig, create_app

    settings = json.loads(os.environ[CONFIG_ENV])
    est_cfg = EstimatorConfig(**settings["estimator"])
    serve_cfg = ServeConfig(**settings["serve"], token=os.environ.get(TOKEN_ENV) or None)
    tune_allocator()
    return create_app(lambda: Estimator.from_pretrained(config=est_cfg), serve_cfg)
