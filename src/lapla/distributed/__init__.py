"""Distributed-training helpers: a DeepSpeed (ZeRO-2/3) strategy that runs on CPU over gloo."""

from lapla.distributed.deepspeed_cpu import DeepSpeedCPUStrategy, disable_shm_comm, use_cpu_accelerator

__all__ = ["DeepSpeedCPUStrategy", "disable_shm_comm", "use_cpu_accelerator"]
