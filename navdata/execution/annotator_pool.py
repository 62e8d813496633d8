"""An actor pool for annotators that declare a model, so the model loads once per replica rather than once per unit.

An annotator class declares its model with `model_resources(options)`, a Ray-style resource request such as
`{"num_gpus": 1}` (`num_cpus` defaults to 1). On a Ray cluster the build serves it from one replica per `num_gpus`
GPUs (one replica when it asks for none); elsewhere, and for annotators without a model, each unit builds its own.
The executor that runs the units knows nothing of this: the build hands the pooled annotator to every unit.
"""

from __future__ import annotations

import contextlib
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from annotators import Annotator, AnnotatorUnavailable, annotator_class, build_annotator
from annotators.records import AnnotationRequest, AnnotationResponse, AnnotatorIdentity
from navdata.execution.executors import (
    MAX_RETRIES,
    Executor,
    ExecutorUnavailable,
    error_summary,
    innermost_error,
    worker_env,
)
from navdata.recipe import ComponentSpec


def model_resources(spec: ComponentSpec) -> dict[str, float] | None:
    """The resources one replica of the annotator's model needs, or None for an annotator without a model."""
    declare = getattr(annotator_class(spec.name), "model_resources", None)
    return None if declare is None else dict(declare(spec.options))


class AnnotatorPool:
    """`with AnnotatorPool(spec, workspace, executor) as pool: pool.annotator` is the pooled annotator (already
    probed where it runs) or None, when each unit builds its own; `pool.facts()` is what the manifest records."""

    def __init__(self, spec: ComponentSpec, workspace: Path | None, executor: Executor) -> None:
        self.spec, self.workspace, self.executor = spec, workspace, executor
        self.annotator: Annotator | None = None
        self._replicas: list[Any] = []
        self._facts: dict[str, Any] | None = None

    def __enter__(self) -> AnnotatorPool:
        resources = model_resources(self.spec)
        if resources is None or self.executor.describe()["kind"] != "ray":
            return self
        try:
            self.annotator = self._start(resources)
        except BaseException:
            self.__exit__()
            raise
        return self

    def _start(self, resources: dict[str, float]) -> Annotator:
        import ray
        from ray.exceptions import RayError

        name = self.spec.name
        gpus, cpus = float(resources.get("num_gpus", 0)), float(resources.get("num_cpus", 1))
        cluster = ray.cluster_resources()
        replicas = int(cluster.get("GPU", 0) // gpus) if gpus else 1
        if replicas < 1:
            raise ExecutorUnavailable(f"annotator {name}: needs {gpus:g} GPU(s) per replica; "
                                      f"the Ray cluster has {cluster.get('GPU', 0):g}")
        if cpus * replicas >= cluster.get("CPU", 0):
            raise ExecutorUnavailable(f"annotator {name}: {replicas} replica(s) of {cpus:g} CPU(s) would leave "
                                      f"none of the cluster's {cluster.get('CPU', 0):g} CPUs for rollouts")
        server = ray.remote(_AnnotatorServer).options(
            num_cpus=cpus, num_gpus=gpus, max_restarts=MAX_RETRIES, max_task_retries=MAX_RETRIES,
            runtime_env={"env_vars": worker_env()},
        )
        self._replicas = [server.remote(name, self.spec.options, self.workspace) for _ in range(replicas)]
        try:
            ray.get([replica.probe.remote() for replica in self._replicas])
            identity = ray.get(self._replicas[0].identity.remote())
        except RayError as error:
            cause = innermost_error(error)
            if isinstance(cause, AnnotatorUnavailable):
                raise cause from None
            raise ExecutorUnavailable(f"annotator {name}: its model server did not start "
                                      f"({error_summary(cause)})") from None
        self._facts = {"annotator": name, "replicas": replicas, "num_cpus": cpus, "num_gpus": gpus}
        return PooledAnnotator(self._replicas, identity)

    def __exit__(self, *exc_info: object) -> None:
        if not self._replicas:
            return
        import ray

        with contextlib.suppress(Exception):
            served = ray.get([replica.served_requests.remote() for replica in self._replicas], timeout=30)
            self._facts = (self._facts or {}) | {"requests_served": sum(served)}
        for replica in self._replicas:
            ray.kill(replica)
        self._replicas = []

    def facts(self) -> dict[str, Any]:
        """`{"annotator_pool": ...}` when a pool served the build, else nothing."""
        return {"annotator_pool": self._facts} if self._facts else {}


class _AnnotatorServer:
    """One replica of a model-backed annotator inside a Ray actor: the model loads once and serves every unit."""

    def __init__(self, name: str, options: Any, workspace: Path | None) -> None:
        self.annotator = build_annotator(name, options, workspace)
        self.served = 0

    def probe(self) -> None:
        self.annotator.probe()  # where the model runs: the driver may have no GPU at all

    def identity(self) -> AnnotatorIdentity:
        return self.annotator.identity

    def annotate(self, requests: list[AnnotationRequest]) -> list[AnnotationResponse]:
        responses = self.annotator.annotate(requests)
        self.served += len(requests)
        return responses

    def served_requests(self) -> int:
        return self.served


class PooledAnnotator:
    """Stands in for the annotator inside a unit: each batch goes to one replica of the pool.

    The replica is chosen from the batch's first request id, so load spreads over the pool; which replica answers
    never changes the answer, because annotators are deterministic given the request (and its seed).
    """

    def __init__(self, replicas: list[Any], identity: AnnotatorIdentity) -> None:
        self.replicas, self._identity = replicas, identity

    @property
    def identity(self) -> AnnotatorIdentity:
        return self._identity

    def annotate(self, requests: Sequence[AnnotationRequest]) -> list[AnnotationResponse]:
        import ray

        if not requests:
            return []
        replica = self.replicas[zlib.crc32(requests[0].request_id.encode()) % len(self.replicas)]
        return ray.get(replica.annotate.remote(list(requests)))
