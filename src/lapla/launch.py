"""Start a training stage with the launcher of ``base.launcher``: the same ``params.yaml`` runs on a
laptop CPU, an 8-GPU node, a multi-node cluster or SLURM; only the profile changes.

    python -m lapla.launch pipeline/finetune.py [ARGS ...]       (dvc.yaml's finetune cmd)
    python -m lapla.launch --dry-run pipeline/finetune.py        (print the command and environment)

``base.launcher`` (processes per node: ``vla.devices``; nodes: ``base.launch.nnodes``):

* ``local``: the script in this process (Lightning spawns ``vla.devices`` CPU processes itself).
* ``torchrun``: ``python -m torch.distributed.run`` with a static rendezvous (``--node_rank``,
  ``--master_addr``, ``--master_port``), so rank 0 is on node 0, where DVC runs and writes outs.
  On a multi-node run every node runs the same command; NODE_RANK / MASTER_ADDR / MASTER_PORT in
  the environment give each node its part (they win over ``base.launch``).
* ``deepspeed``: DeepSpeed's launcher (``deepspeed.launcher.runner``, ``--hostfile`` for
  multi-node), which passes ``--local_rank=N`` to the script: the worker strips it.
* ``slurm``: a batch script (``reports/<stage>/slurm.sbatch``) that starts one ``torchrun`` per node
  with ``srun``, submitted with ``sbatch --wait``: ``dvc repro`` blocks until the job ends and fails
  when it fails (sbatch's exit code is the job's).

Every launcher runs each rank as ``python -m lapla.launch --worker SCRIPT ARGS``, which strips the
``--local_rank`` argument, completes the rank variables, and runs the script in-process. The
environment of every process: ``DS_ACCELERATOR`` (cpu | cuda | npu: DeepSpeed's auto-detection
tries NPU before CUDA, so it is always set), the comm backend (``LAPLA_DIST_BACKEND``: gloo, nccl,
hccl), device visibility (``CUDA_VISIBLE_DEVICES`` / ``ASCEND_RT_VISIBLE_DEVICES`` from
``base.launch.visible_devices``, when set), ``{NCCL,HCCL,GLOO}_SOCKET_IFNAME`` and the rendezvous
(MASTER_ADDR, MASTER_PORT).
"""

from __future__ import annotations

import argparse
import os
import runpy
import shlex
import subprocess
import sys
from pathlib import Path

VISIBLE = {"cuda": "CUDA_VISIBLE_DEVICES", "npu": "ASCEND_RT_VISIBLE_DEVICES"}
IFNAME = {
    "cpu": ("GLOO_SOCKET_IFNAME",),
    "cuda": ("NCCL_SOCKET_IFNAME", "GLOO_SOCKET_IFNAME"),
    "npu": ("HCCL_SOCKET_IFNAME", "GLOO_SOCKET_IFNAME"),
}


def resolve_device(device: str) -> str:
    """``base.device`` -> cpu | cuda | npu (``auto``: CUDA, else an NPU when torch_npu imports, else CPU)."""
    if device != "auto":
        return device
    import torch

    if torch.cuda.is_available():
        return "cuda"
    from lapla.distributed.npu import npu_available

    return "npu" if npu_available() else "cpu"


def stage_name(script: str, args: list[str]) -> str:
    """The reports folder of a run: ``finetune`` (``finetune_<variant>`` with ``--variant``)."""
    name = Path(script).stem
    for i, a in enumerate(args):
        if a == "--variant" and i + 1 < len(args):
            return f"{name}_{args[i + 1]}"
        if a.startswith("--variant="):
            return f"{name}_{a.split('=', 1)[1]}"
    return name


def rendezvous(base, environ) -> tuple[str, int, int]:
    """(master address, master port, node rank): the environment's, else ``base.launch``'s."""
    la = base.launch
    addr = environ.get("MASTER_ADDR") or la.master_addr
    port = int(environ.get("MASTER_PORT") or la.master_port)
    node_rank = int(environ.get("NODE_RANK") or la.node_rank)
    if node_rank >= la.nnodes:
        raise ValueError(
            f"NODE_RANK / base.launch.node_rank = {node_rank}: must be below base.launch.nnodes = {la.nnodes}"
        )
    return addr, port, node_rank


def launch_env(base, device: str, environ=None) -> dict[str, str]:
    """The variables every process of the run gets (added to ``environ``)."""
    environ = os.environ if environ is None else environ
    env = {
        "DS_ACCELERATOR": device,
        "LAPLA_DEVICE": device,
        "LAPLA_LAUNCHER": base.launcher,
        "LAPLA_DIST_BACKEND": environ.get("LAPLA_DIST_BACKEND")
        or {"cpu": "gloo", "cuda": "nccl", "npu": "hccl"}[device],
    }
    la = base.launch
    if la.visible_devices is not None and device in VISIBLE:
        env[VISIBLE[device]] = la.visible_devices
    if la.socket_ifname:
        env.update({k: la.socket_ifname for k in IFNAME[device]})
    if base.launcher != "local":
        addr, port, _ = rendezvous(base, environ)
        env.update(MASTER_ADDR=addr, MASTER_PORT=str(port))
    return env


def worker_command(script: str, args: list[str]) -> list[str]:
    return ["-m", "lapla.launch", "--worker", script, *args]


def launch_command(
    base, devices: int, script: str, args: list[str], python: str = sys.executable, environ=None
) -> list[str]:
    """The command that starts the run (for ``slurm``: the one run inside the batch job, per node)."""
    environ = os.environ if environ is None else environ
    la = base.launch
    if base.launcher == "local":
        return [python, script, *args]
    addr, port, node_rank = rendezvous(base, environ)
    if base.launcher == "torchrun":
        return [
            python,
            "-m",
            "torch.distributed.run",
            f"--nnodes={la.nnodes}",
            f"--nproc_per_node={devices}",
            f"--node_rank={node_rank}",
            f"--master_addr={addr}",
            f"--master_port={port}",
            *worker_command(script, args),
        ]
    if base.launcher == "deepspeed":
        cmd = [
            python,
            "-m",
            "deepspeed.launcher.runner",
            f"--num_nodes={la.nnodes}",
            f"--num_gpus={devices}",
            f"--master_addr={addr}",
            f"--master_port={port}",
        ]
        if la.hostfile:
            cmd.append(f"--hostfile={la.hostfile}")
        elif la.nnodes > 1:
            raise ValueError("base.launcher = 'deepspeed' with base.launch.nnodes > 1 needs base.launch.hostfile")
        return [*cmd, "--module", *worker_command(script, args)[1:]]
    if base.launcher == "slurm":  # inside the job, one task per node: node rank and head node from SLURM
        return [
            python,
            "-m",
            "torch.distributed.run",
            f"--nnodes={la.nnodes}",
            f"--nproc_per_node={devices}",
            "--node_rank=$SLURM_NODEID",
            "--master_addr=$LAPLA_HEAD_NODE",
            f"--master_port={port}",
            *worker_command(script, args),
        ]
    raise ValueError(f"base.launcher = {base.launcher!r}: unknown")


def sbatch_script(
    base, device: str, devices: int, script: str, args: list[str], python: str = sys.executable, stage: str = "train"
) -> str:
    """The batch job of ``base.launcher: slurm``: one srun task per node, each starting torchrun."""
    la, sl = base.launch, base.launch.slurm
    lines = [
        "#!/bin/bash",
        f"#SBATCH --job-name=lapla-{stage}",
        f"#SBATCH --nodes={la.nnodes}",
        "#SBATCH --ntasks-per-node=1",
        f"#SBATCH --cpus-per-task={sl.cpus_per_task}",
        f"#SBATCH --time={sl.time}",
        f"#SBATCH --output={base.reports_dir}/{stage}/slurm-%j.out",
    ]
    if device in VISIBLE:
        lines.append(f"#SBATCH --gres={'gpu' if device == 'cuda' else 'npu'}:{devices}")
    if sl.partition:
        lines.append(f"#SBATCH --partition={sl.partition}")
    if sl.account:
        lines.append(f"#SBATCH --account={sl.account}")
    lines += [f"#SBATCH {opt}" for opt in sl.extra]
    env = launch_env(base, device, {"MASTER_ADDR": "$LAPLA_HEAD_NODE", "MASTER_PORT": str(la.master_port)})
    env.pop("MASTER_ADDR")
    cmd = launch_command(base, devices, script, args, python, {"MASTER_PORT": str(la.master_port), "NODE_RANK": "0"})
    quoted = " ".join(a if a.startswith(("--node_rank=$", "--master_addr=$")) else shlex.quote(a) for a in cmd)
    lines += [
        "set -euo pipefail",
        f"cd {shlex.quote(str(Path.cwd()))}",
        'LAPLA_HEAD_NODE=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)',
        "export LAPLA_HEAD_NODE",
        *(f"export {k}={shlex.quote(v)}" for k, v in sorted(env.items())),
        "export MASTER_ADDR=$LAPLA_HEAD_NODE",
        # the single quotes keep $SLURM_NODEID for the task's own shell (one value per node)
        f"srun --kill-on-bad-exit=1 bash -c {shlex.quote(quoted)}",
    ]
    return "\n".join(lines) + "\n"


def _read_sections(path: str):
    from lapla.config import sections_or_exit

    base, vla = sections_or_exit("launch", "base", "vla", path=path)
    return base, vla


def launch(script: str, args: list[str], params_path: str = "params.yaml", dry_run: bool = False) -> int:
    base, vla = _read_sections(params_path)
    device = resolve_device(base.device)
    env = launch_env(base, device)
    if base.launcher == "local":
        if dry_run:
            print(" ".join(shlex.quote(a) for a in [sys.executable, script, *args]))
            print("\n".join(f"{k}={v}" for k, v in sorted(env.items())))
            return 0
        os.environ.update(env)
        return run_script(script, args)
    stage = stage_name(script, args)
    if base.launcher == "slurm":
        text = sbatch_script(base, device, vla.devices, script, args, stage=stage)
        path = Path(base.reports_dir) / stage / "slurm.sbatch"
        cmd = ["sbatch", "--wait", str(path)]
        if dry_run:
            print(" ".join(cmd))
            print(text, end="")
            return 0
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        proc = subprocess.run(cmd)
        if proc.returncode:
            print(
                f"launch: the SLURM job of {script} failed (sbatch --wait exit code {proc.returncode}); "
                f"its log: {base.reports_dir}/{stage}/slurm-<job id>.out",
                file=sys.stderr,
            )
        return proc.returncode
    cmd = launch_command(base, vla.devices, script, args)
    if dry_run:
        print(" ".join(shlex.quote(a) for a in cmd))
        print("\n".join(f"{k}={v}" for k, v in sorted(env.items())))
        return 0
    return subprocess.run(cmd, env={**os.environ, **env}).returncode


def strip_local_rank(args: list[str]) -> tuple[list[str], int | None]:
    """Remove the ``--local_rank=N`` / ``--local_rank N`` (or ``--local-rank``) DeepSpeed's launcher adds."""
    out, rank, i = [], None, 0
    while i < len(args):
        a = args[i]
        if a in ("--local_rank", "--local-rank") and i + 1 < len(args):
            rank, i = int(args[i + 1]), i + 2
            continue
        if a.startswith(("--local_rank=", "--local-rank=")):
            rank, i = int(a.split("=", 1)[1]), i + 1
            continue
        out.append(a)
        i += 1
    return out, rank


def worker_env(environ, local_rank: int | None) -> dict[str, str]:
    """Rank variables a worker completes: LOCAL_RANK from the argument, and DeepSpeed's LOCAL_SIZE /
    CROSS_RANK as LOCAL_WORLD_SIZE / NODE_RANK (what Lightning and lapla.distributed.env read)."""
    env = {}
    if local_rank is not None and "LOCAL_RANK" not in environ:
        env["LOCAL_RANK"] = str(local_rank)
    if "LOCAL_WORLD_SIZE" not in environ and "LOCAL_SIZE" in environ:
        env["LOCAL_WORLD_SIZE"] = environ["LOCAL_SIZE"]
    if "NODE_RANK" not in environ:
        if "CROSS_RANK" in environ:
            env["NODE_RANK"] = environ["CROSS_RANK"]
        elif "GROUP_RANK" in environ:
            env["NODE_RANK"] = environ["GROUP_RANK"]
    return env


def worker(script: str, args: list[str], params_path: str = "params.yaml", local_rank: int | None = None) -> int:
    args, rank = strip_local_rank(args)
    os.environ.update(worker_env(os.environ, rank if rank is not None else local_rank))
    if "DS_ACCELERATOR" not in os.environ or "LAPLA_LAUNCHER" not in os.environ:
        # a node the outer launcher's environment did not reach (DeepSpeed's multi-node runner)
        base, _ = _read_sections(params_path)
        for k, v in launch_env(base, resolve_device(base.device)).items():
            if k not in VISIBLE.values():  # the launcher set each rank's visibility already
                os.environ.setdefault(k, v)
    if os.environ.get("LAPLA_LAUNCHER") not in ("torchrun", "deepspeed", "slurm"):
        # a launcher started by hand (not through base.launcher): every rank still runs from the start
        os.environ["LAPLA_LAUNCHER"] = "torchrun" if "TORCHELASTIC_RUN_ID" in os.environ else "deepspeed"
    return run_script(script, args)


def run_script(script: str, args: list[str]) -> int:
    """Run ``script`` as ``python script args`` would, in this process; its exit code."""
    sys.argv = [script, *args]
    sys.path.insert(0, str(Path(script).resolve().parent))
    try:
        runpy.run_path(script, run_name="__main__")
    except SystemExit as e:
        code = e.code
        if code is None:
            return 0
        if isinstance(code, int):
            return code
        print(code, file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lapla.launch", description=__doc__.splitlines()[0])
    ap.add_argument("--worker", action="store_true", help="run one rank (what the launchers start)")
    ap.add_argument("--dry-run", action="store_true", help="print the launch command and environment only")
    ap.add_argument("--params", default="params.yaml", help="the params file (default: params.yaml)")
    ap.add_argument("script")
    ap.add_argument("args", nargs=argparse.REMAINDER)
    # DeepSpeed's launcher puts --local_rank=N first (python -m lapla.launch --local_rank=N --worker ...)
    argv, local_rank = strip_local_rank(list(sys.argv[1:] if argv is None else argv))
    a = ap.parse_args(argv)
    if not Path(a.script).is_file():
        print(f"launch: {a.script}: no such script", file=sys.stderr)
        return 2
    if a.worker:
        return worker(a.script, a.args, a.params, local_rank)
    try:
        return launch(a.script, a.args, a.params, a.dry_run)
    except ValueError as e:
        print(f"launch: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
