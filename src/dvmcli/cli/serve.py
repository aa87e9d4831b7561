"""`dvm serve`: the estimator as a warm local web service (an ASGI app on uvicorn)."""

from __future__ import annotations

import ipaddress
import json
import os
from dataclasses import asdict

import click

from dvmcli.cli.app import _console, _estimator_config, cli, estimation_options


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@cli.command()
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to bind; any but loopback needs --token.")  # fmt: skip
@click.option("--port", type=click.IntRange(0, 65535), default=8000, show_default=True)
@click.option("--workers", type=click.IntRange(1, 64), default=1, show_default=True,
              help="Worker processes, each with its own warm estimator.")  # fmt: skip
@click.option("--token", default=None,
              help="Bearer token every API request must carry (default: the DVM_TOKEN environment "
                   "variable; none on loopback without either).")  # fmt: skip
@click.option("--max-upload-mb", type=click.FloatRange(0.001), default=20.0, show_default=True,
              help="Largest request body, MB.")  # fmt: skip
@click.option("--queue", "queue_size", type=click.IntRange(0), default=8, show_default=True,
              help="Requests that may wait per worker while it estimates one; beyond: 503.")  # fmt: skip
@estimation_options
def serve(host, port, workers, token, max_upload_mb, queue_size, weights, detector, rotation, features,
          device, no_timings) -> None:  # fmt: skip
    """Serve the estimator over HTTP: POST /v1/estimate, GET /v1/info, /healthz, /docs and a page at /."""
    import uvicorn

    from dvmcli.serve import CONFIG_ENV, TOKEN_ENV

    token = token or os.environ.get(TOKEN_ENV) or None
    if not _loopback(host) and token is None:
        raise click.UsageError(
            f"--host {host} is reachable from other machines: give --token (or {TOKEN_ENV})"
        )
    est_cfg = _estimator_config(weights, detector, rotation, device, no_timings, features)
    serve_cfg = {"max_upload_bytes": int(max_upload_mb * 1024 * 1024), "queue_size": queue_size}
    con = _console()
    con.print(f"dvm serve on http://{host}:{port}/ ({workers} worker{'s' * (workers > 1)}; "
              f"API at /v1, docs at /docs{', bearer token required' if token else ''})")  # fmt: skip
    if workers == 1:
        from dvmcli.api import Estimator
        from dvmcli.runtime import tune_allocator
        from dvmcli.serve.app import ServeConfig, create_app

        tune_allocator()
        app = create_app(
            lambda: Estimator.from_pretrained(config=est_cfg), ServeConfig(**serve_cfg, token=token)
        )
        uvicorn.run(app, host=host, port=port, log_level="warning")
        return
    os.environ[CONFIG_ENV] = json.dumps({"estimator": asdict(est_cfg), "serve": serve_cfg})
    if token:
        os.environ[TOKEN_ENV] = token
    uvicorn.run("dvmcli.serve:worker_app", factory=True, host=host, port=port, workers=workers,
                log_level="warning")  # fmt: skip
