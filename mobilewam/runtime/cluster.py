"""Ray connection policy (one for every entry point) and the KubeRay worker-pool resources.

``connect_ray(num_cpus=None, *, address=None)`` joins the cluster named by ``address`` or ``RAY_ADDRESS``
(``ray job submit`` sets it for the job's driver), else starts a private local Ray; ``pool_resources`` steers
tasks and actors onto a KubeRay worker group when the cluster has it. Ray is imported inside the functions only.
"""
from __future__ import annotations

import os

# Custom Ray resources advertised by the KubeRay worker groups (infra/k8s/base/raycluster.yaml).
POOL_RESOURCES = {"cpu": "mobilewam_cpu", "gpu": "mobilewam_gpu"}
# Amount asked per task/actor: tiny, so the pool resource only steers placement and CPU/GPU still count.
POOL_RESOURCE_AMOUNT = 0.001


def connect_ray(num_cpus: int | None = None, *, address: str | None = None) -> bool | None:
    """Connect to Ray once per process; returns True when it started a private local Ray (its resources are this
    machine's, nothing will join), False when it joined a cluster, None when Ray was connected already.

    * ``address`` (or env ``RAY_ADDRESS``, which ``ray job submit`` sets for the job's driver) given:
      ``ray.init(address=...)``; ``"auto"`` finds a cluster started on this machine with ``ray start``.
      ``num_cpus`` is ignored there (the cluster owns its resources).
    * otherwise: a private local Ray with ``num_cpus`` CPUs (all if None) and no dashboard. A cluster
      already running on the machine is never joined silently: pass ``--ray-address auto`` for that.
    """
    import ray  # lazy: `--help` of a job does not import Ray

    if ray.is_initialized():
        return None
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address and address.startswith(("http://", "https://")):
        raise ValueError(f"Ray address {address!r} is a job API (dashboard) address, which `ray job submit` "
                         "takes; to run this job on that cluster submit it with `ray job submit`, or pass the "
                         "cluster's GCS address (host:6379) or 'auto'")
    if address:
        ray.init(address=address, log_to_driver=True)
        where = f"cluster at {address}"
    else:
        ray.init(num_cpus=num_cpus, include_dashboard=False)
        where = f"local Ray ({num_cpus if num_cpus is not None else 'all'} CPUs)"
    res = ray.cluster_resources()
    print(f"[mobilewam] connected to {where}: CPU={res.get('CPU', 0):g} GPU={res.get('GPU', 0):g}", flush=True)
    return not address


def pool_resources(pool: str) -> dict[str, float]:
    """Ray ``resources=`` that pin a task/actor to a KubeRay worker group, if this cluster has that group.

    ``pool`` is ``"cpu"`` (simulation, conversion, evaluation) or ``"gpu"`` (training, encoding). On a
    cluster without the custom resource (a laptop, a test cluster) this returns ``{}``, so the same code runs
    everywhere. Needs a connected Ray. Use: ``Actor.options(resources=pool_resources("cpu")).remote()``.
    """
    import ray

    if pool not in POOL_RESOURCES:
        raise ValueError(f"unknown worker pool {pool!r}; choose from {sorted(POOL_RESOURCES)}")
    name = POOL_RESOURCES[pool]
    return {name: POOL_RESOURCE_AMOUNT} if ray.cluster_resources().get(name, 0) > 0 else {}
