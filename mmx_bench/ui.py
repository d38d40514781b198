"""``make ui``: the MLflow UI on loopback over the suite's store, and links that land on the runs."""

from __future__ import annotations

import os
import sys

from mmx_bench import tracking


def run_links(base: str) -> list[str]:
    """One link per mmx experiment, opening its runs table (not MLflow 3's GenAI view)."""
    c = tracking.client()
    exps = [e for e in c.search_experiments() if e.name.startswith("mmx-")]
    return [f"{e.name:12s} {base}/#/experiments/{e.experiment_id}/runs?workflowType=machine_learning" for e in exps]


def serve(port: int) -> None:
    uri = tracking.check_tracking_uri()
    if uri.startswith(("http://", "https://")):
        print(f"the store is a server already: {uri}")
        print("\n".join(run_links(uri.rstrip("/"))))
        return
    base = f"http://127.0.0.1:{port}"
    links = run_links(base)
    print(f"MLflow UI over {uri} at {base} (Ctrl-C to stop). The runs tables:")
    print("\n".join(links) if links else "  (no mmx experiments yet: run make flops or make table2 first)", flush=True)
    mlflow = os.path.join(os.path.dirname(sys.executable), "mlflow")
    os.execv(mlflow, [mlflow, "server", "--backend-store-uri", uri, "--host", "127.0.0.1", "--port", str(port),
                      "--workers", "1"])
