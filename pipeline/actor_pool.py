"""The converters' Ray actor pool: one worker object per actor, items fanned out, results gathered.

``run_pool(WorkerClass, settings, items, "method", workers=n)``: each actor is ``WorkerClass(settings)`` (it loads
its heavy state once: a VAE on its GPU where the cluster has GPUs, a dataset writer into the shared output
folder) and ``method(item)`` returns a list of result dicts. Items go out with ``ray.util.ActorPool.map_unordered``
(an idle actor takes the next one); this plays the part of a Ray Data ``map_batches`` actor pool while each item
(a bag, an episode) streams through one actor with bounded memory. ``workers <= 1`` without Ray runs the same
class in-process (the caller's torch and OpenCV thread counts restored afterwards).
"""
from __future__ import annotations

from typing import Any


def run_pool(worker_cls, settings: dict, items: list, method: str, *, workers: int = 1,
             use_ray: bool | None = None, desc: str = "", unit: str = "item", progress: bool = True) -> list[dict]:
    from tqdm import tqdm

    use_ray = (workers > 1) if use_ray is None else use_ray
    results: list[dict] = []
    bar = tqdm(total=len(items), desc=desc, unit=unit, disable=not progress)
    try:
        if use_ray and items:
            results = _ray_map(worker_cls, settings, items, method, workers, bar)
        elif items:
            import cv2
            import torch

            # the worker sets its own thread counts (torch, OpenCV); restore the caller's
            threads, cv_threads = torch.get_num_threads(), cv2.getNumThreads()
            try:
                worker = worker_cls(settings)
                for item in items:
                    results.extend(getattr(worker, method)(item))
                    bar.update(1)
            finally:
                torch.set_num_threads(threads)
                cv2.setNumThreads(cv_threads)
    finally:
        bar.close()
    return results


def _ray_map(worker_cls, settings: dict, items: list, method: str, workers: int, bar) -> list[dict]:
    import ray
    from ray.util import ActorPool

    from mobilewam.runtime.cluster import connect_ray

    connect_ray(max(workers, 1))  # no-op when connected; joins RAY_ADDRESS, else a private local Ray
    gpus = int(ray.cluster_resources().get("GPU", 0))
    n = max(1, min(workers, gpus) if gpus else workers)
    actor = ray.remote(num_cpus=1, num_gpus=1 if gpus else 0)(worker_cls)
    actors = [actor.remote(settings) for _ in range(min(n, len(items)))]
    results: list[Any] = []
    try:
        for res in ActorPool(actors).map_unordered(lambda a, x: getattr(a, method).remote(x), list(items)):
            results.extend(res)
            bar.update(1)
    finally:
        for a in actors:  # free their VAEs now, not when the driver exits
            ray.kill(a, no_restart=True)
    return results
