"""Assembly of the inference service: load policies (in the executor), batchers, gRPC server."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

from rewind.api.v1 import inference_service_pb2 as inf_pb2
from rewind.api.v1 import inference_service_pb2_grpc as inf_grpc
from rewind.policies.base import ChunkPolicy
from services.common.server import GrpcServer
from services.inference.batcher import DynamicBatcher
from services.inference.servicer import InferenceServicer
from services.inference.settings import InferenceSettings

log = logging.getLogger(__name__)
SERVICE_NAME = inf_pb2.DESCRIPTOR.services_by_name["InferenceService"].full_name


class InferenceServer:
    """``await start()`` loads the policies, then reports SERVING; ``await stop()``."""

    def __init__(self, settings: InferenceSettings, policies: Sequence[ChunkPolicy] | None = None) -> None:
        if policies is None and not settings.policy_paths:
            raise ValueError("no policies: set REWIND_INFERENCE_POLICIES to checkpoint directories")
        self.settings = settings
        self._given = list(policies) if policies is not None else None
        # One thread: torch work is serialized (it parallelizes internally) and never on the loop.
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="torch")
        self.grpc = GrpcServer(settings)
        self.batchers: dict[str, DynamicBatcher] = {}
        self._servicer: InferenceServicer | None = None

    def _load(self) -> list[ChunkPolicy]:
        if self.settings.torch_threads:
            import torch

            torch.set_num_threads(self.settings.torch_threads)
        if self._given is not None:  # the caller's own objects: tuning them is the caller's choice
            return self._given
        from rewind.policies import load_policy

        policies = [load_policy(p, device=self.settings.device) for p in self.settings.policy_paths]
        if self.settings.tune_threads and self.settings.device == "cpu":
            from rewind.policies.threads import probe_observation

            for p in policies:
                chosen = p.tune_threads(probe_observation(p.spec))
                log.info(
                    "batch-1 threads chosen",
                    extra={"policy": p.spec.policy_id, "threads": chosen or "process default"},
                )
        return policies

    async def start(self) -> int:
        loop = asyncio.get_running_loop()
        policies = await loop.run_in_executor(self.executor, self._load)
        for p in policies:
            pid = p.spec.policy_id
            if pid in self.batchers:
                raise ValueError(f"two policies share the id {pid!r}")
            self.batchers[pid] = DynamicBatcher(
                p,
                self.executor,
                max_batch=self.settings.max_batch,
                max_wait_s=self.settings.max_wait_ms / 1000.0,
            )
        default = self.settings.default_policy or policies[0].spec.policy_id
        self._servicer = InferenceServicer(self.batchers, default)
        self.grpc.add_service(inf_grpc.add_InferenceServiceServicer_to_server, self._servicer, SERVICE_NAME)
        port = await self.grpc.start()
        for b in self.batchers.values():
            b.start()
        await self.grpc.set_serving()
        log.info("policies loaded", extra={"policies": sorted(self.batchers), "default": default})
        return port

    @property
    def address(self) -> str:
        return self.grpc.address

    async def stop(self, grace_s: float | None = None) -> None:
        await self.grpc.stop(grace_s)
        for b in self.batchers.values():
            await b.stop()
        self.executor.shutdown(wait=False, cancel_futures=True)


def create_server(
    settings: InferenceSettings, *, policies: Sequence[ChunkPolicy] | None = None
) -> InferenceServer:
    """The service for ``settings`` (``policies`` may be given directly instead of checkpoint paths)."""
    return InferenceServer(settings, policies)
