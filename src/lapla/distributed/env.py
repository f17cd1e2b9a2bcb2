"""Where this process stands in a multi-process run, from the environment its launcher set.

Launchers: ``torchrun`` (torchelastic: RANK, LOCAL_RANK, WORLD_SIZE, LOCAL_WORLD_SIZE, GROUP_RANK),
DeepSpeed's (RANK, LOCAL_RANK, WORLD_SIZE, LOCAL_SIZE, CROSS_RANK; ``lapla.launch --worker`` maps
the last two to LOCAL_WORLD_SIZE and NODE_RANK), and Lightning's own subprocess launcher (a CPU
``Trainer(devices=N)`` started without one: LOCAL_RANK, NODE_RANK, WORLD_SIZE in the children it
spawns after rank 0 has prepared everything).

A run is *launched externally* when every rank runs the stage script from its start (torchrun,
DeepSpeed, SLURM via ``lapla.launch``): then the process group is formed up front
(:func:`init_process_group`), rank 0 alone prepares shared files while the others wait
(:func:`rank_zero_first`), and rank 0's decisions reach the others (:func:`broadcast_object`).
Under Lightning's subprocess launcher rank 0 does all of that before the others exist, so nothing
here waits (the process group is not formed yet when the script starts)."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

EXTERNAL_LAUNCHERS = ("torchrun", "deepspeed", "slurm")
BACKENDS = {"cpu": "gloo", "cuda": "nccl", "npu": "hccl"}


def _int(name: str, default: int) -> int:
    value = os.environ.get(name, "")
    return int(value) if value.strip() else default


def global_rank() -> int:
    if "RANK" in os.environ:
        return _int("RANK", 0)
    # Lightning's subprocess launcher (one node): NODE_RANK * processes per node + LOCAL_RANK
    per_node = _int("LOCAL_WORLD_SIZE", 0) or _int("WORLD_SIZE", 1)
    return _int("NODE_RANK", 0) * per_node + _int("LOCAL_RANK", 0)


def local_rank() -> int:
    return _int("LOCAL_RANK", 0)


def world_size() -> int:
    return _int("WORLD_SIZE", 1)


def is_rank_zero() -> bool:
    return global_rank() == 0


def launched_externally() -> bool:
    """Every rank runs the stage from its start (torchrun, DeepSpeed's launcher, SLURM + torchrun)."""
    if os.environ.get("LAPLA_LAUNCHER") in EXTERNAL_LAUNCHERS:
        return True
    import torch.distributed as dist

    return dist.is_available() and dist.is_torchelastic_launched()


def processes(default_devices: int) -> tuple[int, int]:
    """(devices per node, nodes) for ``Trainer``: the launcher's when launched externally (Lightning
    checks that their product is WORLD_SIZE), else ``default_devices`` on one node."""
    if not launched_externally():
        return default_devices, 1
    world = world_size()
    per_node = _int("LOCAL_WORLD_SIZE", 0) or _int("LOCAL_SIZE", 0) or world
    if world % per_node:
        raise RuntimeError(f"WORLD_SIZE={world} is not a multiple of LOCAL_WORLD_SIZE={per_node}")
    return per_node, world // per_node


def comm_backend(device: str) -> str:
    """The collective backend of a device type (LAPLA_DIST_BACKEND, set by lapla.launch, wins)."""
    return os.environ.get("LAPLA_DIST_BACKEND") or BACKENDS[device]


def init_process_group(device: str) -> bool:
    """Form the default process group now when launched externally with more than one process (so
    rank 0 can prepare files and broadcast before ``Trainer.fit``; Lightning and DeepSpeed reuse an
    existing group). Returns whether a group is initialised."""
    import torch.distributed as dist

    if dist.is_initialized():
        return True
    if not (launched_externally() and world_size() > 1):
        return False
    if device == "cuda":
        import torch

        torch.cuda.set_device(local_rank())
    elif device == "npu":
        import torch

        torch.npu.set_device(local_rank())
    dist.init_process_group(backend=comm_backend(device), rank=global_rank(), world_size=world_size())
    return True


_OBJECT_GROUP = None


def _object_group():
    """A gloo group for Python objects (broadcast_object_list on NCCL/HCCL would need device tensors)."""
    global _OBJECT_GROUP
    import torch.distributed as dist

    if _OBJECT_GROUP is None:
        _OBJECT_GROUP = dist.group.WORLD if dist.get_backend() == "gloo" else dist.new_group(backend="gloo")
    return _OBJECT_GROUP


def _grouped() -> bool:
    import torch.distributed as dist

    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def barrier() -> None:
    if _grouped():
        import torch.distributed as dist

        dist.barrier(group=_object_group())


def broadcast_object(obj=None, src: int = 0):
    """Rank ``src``'s ``obj`` on every rank (unchanged without a process group)."""
    if not _grouped():
        return obj
    import torch.distributed as dist

    box = [obj]
    dist.broadcast_object_list(box, src=src, group=_object_group())
    return box[0]


@contextlib.contextmanager
def rank_zero_first() -> Iterator[bool]:
    """Rank 0 runs the block first (e.g. builds and saves a file), then the other ranks (which find
    it there). Yields whether this is rank 0. A plain block without a process group."""
    zero = is_rank_zero()
    if not zero:
        barrier()
    yield zero
    if zero:
        barrier()
