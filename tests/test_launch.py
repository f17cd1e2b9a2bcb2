"""lapla.launch: the commands and environment of each base.launcher, DeepSpeed's --local_rank,
SLURM through `sbatch --wait` (with stand-ins for sbatch/srun/scontrol that run the job here), and
lapla.distributed.env's ranks."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from conftest import repo_params, venv_env

from lapla.config import validate_section


def _base(**changes):
    raw = repo_params()["base"]
    for k, v in changes.items():
        if isinstance(v, dict):
            raw[k] = {**raw.get(k, {}), **v}
        else:
            raw[k] = v
    return validate_section("base", raw)


def test_params_default_is_local_and_bad_values_are_named():
    base = validate_section("base", repo_params()["base"])
    assert base.launcher == "local" and base.launch.nnodes == 1
    from lapla.config import ParamsError

    with pytest.raises(ParamsError, match=r"base.launcher = 'mpirun'"):
        validate_section("base", {"launcher": "mpirun"})
    with pytest.raises(ParamsError, match=r"base.launch.master_port = 80"):
        validate_section("base", {"launch": {"master_port": 80}})
    with pytest.raises(ParamsError, match=r"base.launch.slurm.gpus: unknown key"):
        validate_section("base", {"launch": {"slurm": {"gpus": 8}}})


def test_local_runs_the_script_itself():
    from lapla.launch import launch_command, launch_env

    base = _base()
    assert launch_command(base, 1, "pipeline/finetune.py", ["--variant", "ar_tokens"], python="py") == [
        "py",
        "pipeline/finetune.py",
        "--variant",
        "ar_tokens",
    ]
    env = launch_env(base, "cpu", {})
    assert env["DS_ACCELERATOR"] == "cpu" and env["LAPLA_DIST_BACKEND"] == "gloo"
    assert "MASTER_ADDR" not in env and "CUDA_VISIBLE_DEVICES" not in env


def test_torchrun_single_and_multi_node():
    from lapla.launch import launch_command, launch_env

    base = _base(launcher="torchrun", device="cuda", launch={"visible_devices": "0,1,2,3,4,5,6,7"})
    cmd = launch_command(base, 8, "pipeline/finetune.py", [], python="py", environ={})
    assert cmd == [
        "py",
        "-m",
        "torch.distributed.run",
        "--nnodes=1",
        "--nproc_per_node=8",
        "--node_rank=0",
        "--master_addr=127.0.0.1",
        "--master_port=29500",
        "-m",
        "lapla.launch",
        "--worker",
        "pipeline/finetune.py",
    ]
    env = launch_env(base, "cuda", {})
    assert env["CUDA_VISIBLE_DEVICES"] == "0,1,2,3,4,5,6,7" and env["DS_ACCELERATOR"] == "cuda"
    assert env["LAPLA_DIST_BACKEND"] == "nccl" and env["MASTER_PORT"] == "29500"

    # 4 nodes: the same params on every node, the node's rank and the head from the environment
    base = _base(
        launcher="torchrun",
        device="npu",
        launch={"nnodes": 4, "master_addr": "10.0.0.1", "socket_ifname": "eth0", "visible_devices": "0,1"},
    )
    node = {"NODE_RANK": "3", "MASTER_ADDR": "head-0", "MASTER_PORT": "31000"}
    cmd = launch_command(base, 2, "pipeline/finetune.py", [], python="py", environ=node)
    assert "--nnodes=4" in cmd and "--node_rank=3" in cmd and "--master_addr=head-0" in cmd
    assert "--master_port=31000" in cmd and "--nproc_per_node=2" in cmd
    env = launch_env(base, "npu", node)
    assert env["ASCEND_RT_VISIBLE_DEVICES"] == "0,1" and env["DS_ACCELERATOR"] == "npu"
    assert env["LAPLA_DIST_BACKEND"] == "hccl" and env["HCCL_SOCKET_IFNAME"] == env["GLOO_SOCKET_IFNAME"] == "eth0"
    assert env["MASTER_ADDR"] == "head-0" and "CUDA_VISIBLE_DEVICES" not in env
    with pytest.raises(ValueError, match="must be below base.launch.nnodes"):
        launch_command(base, 2, "pipeline/finetune.py", [], environ={"NODE_RANK": "4"})


def test_deepspeed_launcher_and_local_rank_stripped():
    from lapla.launch import launch_command, strip_local_rank, worker_env

    base = _base(launcher="deepspeed", device="cuda")
    cmd = launch_command(base, 8, "pipeline/finetune.py", ["--variant", "ar_tokens"], python="py", environ={})
    assert cmd[:3] == ["py", "-m", "deepspeed.launcher.runner"] and "--num_gpus=8" in cmd
    assert cmd[-6:] == ["--module", "lapla.launch", "--worker", "pipeline/finetune.py", "--variant", "ar_tokens"]
    with pytest.raises(ValueError, match="needs base.launch.hostfile"):
        launch_command(_base(launcher="deepspeed", launch={"nnodes": 2}), 8, "x.py", [], environ={})
    cmd = launch_command(
        _base(launcher="deepspeed", launch={"nnodes": 2, "hostfile": "hosts"}), 8, "x.py", [], environ={}
    )
    assert "--hostfile=hosts" in cmd and "--num_nodes=2" in cmd

    assert strip_local_rank(["--variant", "ar_tokens", "--local_rank=3"]) == (["--variant", "ar_tokens"], 3)
    assert strip_local_rank(["--local_rank", "1", "--x"]) == (["--x"], 1)
    assert strip_local_rank(["--local-rank=2"]) == ([], 2)
    assert strip_local_rank(["--x"]) == (["--x"], None)
    env = worker_env({"RANK": "9", "WORLD_SIZE": "16", "LOCAL_SIZE": "8", "CROSS_RANK": "1"}, 1)
    assert env == {"LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "8", "NODE_RANK": "1"}


def test_deepspeed_launcher_runs_the_workers(tmp_path):
    """base.launcher: deepspeed through DeepSpeed's real launcher (2 CPU processes): it passes
    `--local_rank=N` (before the worker's own arguments); each rank's script sees its own arguments
    only, and the rank variables Lightning and lapla.distributed.env read."""
    import json

    params = repo_params()
    params["base"].update(launcher="deepspeed", launch={"master_port": 29100 + os.getpid() % 500})
    params["vla"]["devices"] = 2
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (tmp_path / "show.py").write_text(
        "import json, os, sys\nopen(f\"seen-{os.environ['RANK']}.json\", 'w').write(json.dumps({'argv': sys.argv[1:], "
        "**{k: os.environ.get(k) for k in ('RANK', 'LOCAL_RANK', 'WORLD_SIZE', 'LOCAL_WORLD_SIZE', 'NODE_RANK', "
        "'DS_ACCELERATOR', 'LAPLA_LAUNCHER', 'LAPLA_DIST_BACKEND')}}))\n"
    )
    env = venv_env(OMP_NUM_THREADS="1")
    for k in (
        "RANK",
        "LOCAL_RANK",
        "WORLD_SIZE",
        "LOCAL_WORLD_SIZE",
        "NODE_RANK",
        "DS_ACCELERATOR",
        "LAPLA_LAUNCHER",
        "MASTER_ADDR",
        "MASTER_PORT",
    ):
        env.pop(k, None)
    proc = subprocess.run(
        [sys.executable, "-m", "lapla.launch", "show.py", "--variant", "M1"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    seen = [json.loads(p.read_text()) for p in sorted(tmp_path.glob("seen-*.json"))]
    assert [r["RANK"] for r in seen] == ["0", "1"], proc.stdout[-2000:]
    for rank, r in enumerate(seen):
        assert r == {
            "argv": ["--variant", "M1"],
            "RANK": str(rank),
            "LOCAL_RANK": str(rank),
            "WORLD_SIZE": "2",
            "LOCAL_WORLD_SIZE": "2",
            "NODE_RANK": "0",
            "DS_ACCELERATOR": "cpu",
            "LAPLA_LAUNCHER": "deepspeed",
            "LAPLA_DIST_BACKEND": "gloo",
        }


def test_worker_accepts_local_rank_first(tmp_path):
    """DeepSpeed's launcher starts `python -m lapla.launch --local_rank=N --worker SCRIPT ...`."""
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(repo_params(), sort_keys=False))
    (tmp_path / "s.py").write_text("import os, sys\nprint(os.environ['LOCAL_RANK'], sys.argv[1:])\nsys.exit(3)\n")
    env = venv_env()
    for k in ("LOCAL_RANK", "LAPLA_LAUNCHER", "DS_ACCELERATOR"):
        env.pop(k, None)
    proc = subprocess.run(
        [sys.executable, "-m", "lapla.launch", "--local_rank=1", "--worker", "s.py", "--x"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 3 and proc.stdout.strip() == "1 ['--x']", proc.stderr


def test_sbatch_script():
    from lapla.launch import sbatch_script

    base = _base(
        launcher="slurm",
        device="cuda",
        launch={
            "nnodes": 2,
            "master_port": 29600,
            "slurm": {"partition": "gpu", "account": "proj", "time": "02:00:00", "extra": ["--exclusive"]},
        },
    )
    text = sbatch_script(
        base, "cuda", 8, "pipeline/finetune.py", ["--variant", "ar_tokens"], python="py", stage="finetune_ar_tokens"
    )
    for line in (
        "#SBATCH --nodes=2",
        "#SBATCH --ntasks-per-node=1",
        "#SBATCH --gres=gpu:8",
        "#SBATCH --partition=gpu",
        "#SBATCH --account=proj",
        "#SBATCH --time=02:00:00",
        "#SBATCH --exclusive",
        "#SBATCH --output=reports/finetune_ar_tokens/slurm-%j.out",
        "export DS_ACCELERATOR=cuda",
        "export LAPLA_DIST_BACKEND=nccl",
        "export LAPLA_LAUNCHER=slurm",
    ):
        assert line in text.splitlines(), (line, text)
    srun = text.splitlines()[-1]
    assert srun.startswith("srun --kill-on-bad-exit=1 bash -c ")
    assert "--node_rank=$SLURM_NODEID --master_addr=$LAPLA_HEAD_NODE --master_port=29600" in srun
    assert "--nnodes=2 --nproc_per_node=8" in srun and srun.endswith("--variant ar_tokens'")
    subprocess.run(["bash", "-n"], input=text, text=True, check=True)


def _fake_slurm(bin_dir: Path, log: Path) -> None:
    """sbatch --wait runs the batch script here; srun runs its command once as node 0."""
    bin_dir.mkdir()
    scripts = {
        "sbatch": f"""#!/bin/bash
echo "sbatch $*" >> {log}
[ "$1" = "--wait" ] || {{ echo "sbatch stand-in: expected --wait first" >&2; exit 9; }}
SLURM_JOB_ID=42 SLURM_JOB_NODELIST=node0 bash "$2"
""",
        "srun": f"""#!/bin/bash
echo "srun $*" >> {log}
while [[ "$1" == --* ]]; do shift; done
SLURM_NODEID=0 exec "$@"
""",
        "scontrol": "#!/bin/bash\necho 127.0.0.1\n",
    }
    for name, text in scripts.items():
        p = bin_dir / name
        p.write_text(text)
        p.chmod(p.stat().st_mode | stat.S_IEXEC)


@pytest.mark.parametrize("exit_code", [0, 5])
def test_slurm_waits_and_fails_with_the_job(tmp_path, exit_code):
    """`python -m lapla.launch` under base.launcher: slurm submits with `sbatch --wait` and exits
    with the job's code; inside the job, torchrun starts the worker, which runs the script."""
    params = repo_params()
    params["base"].update(launcher="slurm", launch={"master_port": 29000 + exit_code * 7 + os.getpid() % 500})
    params["vla"]["devices"] = 1
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (tmp_path / "job.py").write_text(
        "import os, sys\nopen('ran-rank-' + os.environ['RANK'], 'w').write("
        "os.environ['LAPLA_LAUNCHER'])\n"
        f"sys.exit({exit_code})\n"
    )
    log = tmp_path / "slurm.log"
    _fake_slurm(tmp_path / "bin", log)
    env = venv_env(OMP_NUM_THREADS="1")
    env["PATH"] = f"{tmp_path / 'bin'}{os.pathsep}{env['PATH']}"
    for k in ("MASTER_ADDR", "MASTER_PORT", "NODE_RANK", "RANK", "LOCAL_RANK", "WORLD_SIZE"):
        env.pop(k, None)
    proc = subprocess.run(
        [sys.executable, "-m", "lapla.launch", "job.py"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (proc.returncode == 0) == (exit_code == 0), proc.stderr[-3000:]  # torchrun exits 1 on a failed rank
    calls = log.read_text().splitlines()
    assert calls[0] == "sbatch --wait reports/job/slurm.sbatch" and calls[1].startswith("srun --kill-on-bad-exit=1")
    assert (tmp_path / "ran-rank-0").read_text() == "slurm"
    if exit_code:
        assert "the SLURM job of job.py failed" in proc.stderr


def test_dry_run_prints_the_command(tmp_path):
    params = repo_params()
    params["base"].update(launcher="torchrun")
    params["vla"]["devices"] = 2
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (tmp_path / "s.py").write_text("raise SystemExit('must not run')\n")
    proc = subprocess.run(
        [sys.executable, "-m", "lapla.launch", "--dry-run", "s.py"],
        cwd=tmp_path,
        env=venv_env(),
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert "torch.distributed.run --nnodes=1 --nproc_per_node=2" in proc.stdout and "DS_ACCELERATOR=cpu" in proc.stdout


def test_ranks_from_the_environment(monkeypatch):
    from lapla.distributed import env as denv

    for k in (
        "RANK",
        "LOCAL_RANK",
        "WORLD_SIZE",
        "LOCAL_WORLD_SIZE",
        "NODE_RANK",
        "LAPLA_LAUNCHER",
        "TORCHELASTIC_RUN_ID",
        "LOCAL_SIZE",
        "LAPLA_DIST_BACKEND",
    ):
        monkeypatch.delenv(k, raising=False)
    assert denv.global_rank() == 0 and denv.world_size() == 1 and not denv.launched_externally()
    assert denv.processes(3) == (3, 1)
    monkeypatch.setenv("LOCAL_RANK", "1")  # a child of Lightning's own subprocess launcher
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert denv.global_rank() == 1 and not denv.is_rank_zero() and not denv.launched_externally()
    monkeypatch.setenv("LAPLA_LAUNCHER", "torchrun")
    monkeypatch.setenv("RANK", "5")
    monkeypatch.setenv("WORLD_SIZE", "16")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")
    assert denv.launched_externally() and denv.global_rank() == 5 and denv.processes(1) == (8, 2)
    assert denv.comm_backend("npu") == "hccl" and denv.comm_backend("cuda") == "nccl"
    monkeypatch.setenv("LAPLA_DIST_BACKEND", "gloo")
    assert denv.comm_backend("cuda") == "gloo"
    # no process group: the helpers are plain
    assert denv.broadcast_object("x") == "x"
    with denv.rank_zero_first() as first:
        assert first is False


def test_strategy_for_devices_and_backends(monkeypatch):
    from lightning.pytorch.strategies import DDPStrategy

    from lapla.vla.train import strategy_for

    for k in ("LAPLA_LAUNCHER", "RANK", "WORLD_SIZE", "LOCAL_WORLD_SIZE", "LAPLA_DIST_BACKEND", "TORCHELASTIC_RUN_ID"):
        monkeypatch.delenv(k, raising=False)
    assert strategy_for(validate_section("vla", {})) == "auto"
    s = strategy_for(validate_section("vla", {"strategy": "ddp"}), "cuda")
    assert isinstance(s, DDPStrategy) and s.process_group_backend == "nccl"
    monkeypatch.setenv("LAPLA_LAUNCHER", "torchrun")  # 2 processes from the launcher, vla.devices = 1
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    s = strategy_for(validate_section("vla", {}))
    assert isinstance(s, DDPStrategy) and s.process_group_backend == "gloo"
    with pytest.raises(NotImplementedError, match="zero_stage = 3 on 2 processes"):
        strategy_for(validate_section("vla", {"strategy": "deepspeed", "zero_stage": 3}))


def test_deepspeed_precision_rule():
    from lapla.config import ParamsError

    assert validate_section("vla", {"strategy": "deepspeed", "train": {"precision": "bf16-true"}})
    assert validate_section("vla", {"strategy": "ddp", "train": {"precision": "bf16-mixed"}})
    with pytest.raises(ParamsError, match=r"vla.train.precision = 'bf16-mixed': DeepSpeed's bf16 mode"):
        validate_section("vla", {"strategy": "deepspeed", "train": {"precision": "bf16-mixed"}})
