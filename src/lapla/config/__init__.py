"""Typed sections of ``params.yaml``, one module per stage, validated before any compute.

``load_section("extract")`` validates the ``extract`` section with ``lapla.config.extract.Params``
(a stage's module is found by its name, so adding a stage touches no shared file and a stage's
DVC deps can list exactly the config modules it reads). Every model forbids unknown keys, and a
failure is a :class:`ParamsError` whose message names each bad key by its full path and the bad
value, e.g. ``extract.metadrive.traffic_density = 1.5: Input should be less than or equal to 1``.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

PARAMS_FILE = "params.yaml"

NonNegInt = Annotated[int, Field(ge=0)]
PosInt = Annotated[int, Field(ge=1)]


class ParamsError(ValueError):
    """params.yaml is missing, malformed, or a value is invalid."""


class KeyValueError(ValueError):
    """Raised by cross-field checks: names the offending key (relative to the model) and value."""

    def __init__(self, key: str, value: Any, message: str):
        super().__init__(f"{key} = {value!r}: {message}")
        self.key, self.value, self.message = key, value, message


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SlurmParams(Section):
    """``base.launcher: slurm``: the batch job ``sbatch --wait`` submits (see lapla.launch)."""

    partition: str | None = None
    account: str | None = None
    time: str = "24:00:00"
    cpus_per_task: PosInt = 8  # per node (one srun task per node starts torchrun)
    extra: list[str] = []  # more sbatch options, e.g. ["--qos=high", "--exclusive"]


class LaunchParams(Section):
    """How ``python -m lapla.launch`` starts a training stage. Processes per node: ``vla.devices``.
    MASTER_ADDR, MASTER_PORT and NODE_RANK in the environment win over the values here (they are
    per-node facts; one params.yaml serves every node)."""

    nnodes: PosInt = 1
    node_rank: NonNegInt = 0
    master_addr: str = "127.0.0.1"
    master_port: int = Field(29500, ge=1024, le=65535)
    hostfile: str | None = None  # deepspeed launcher: the hostfile of a multi-node run
    visible_devices: str | None = None  # CUDA_VISIBLE_DEVICES / ASCEND_RT_VISIBLE_DEVICES, e.g. "0,1,2,3"
    socket_ifname: str | None = None  # NCCL/HCCL/GLOO_SOCKET_IFNAME of a multi-node run, e.g. "ib0"
    slurm: SlurmParams = SlurmParams()


class BaseParams(Section):
    """Settings every stage shares."""

    seed: NonNegInt = 0
    device: Literal["cpu", "cuda", "npu", "auto"] = "cpu"
    launcher: Literal["local", "torchrun", "deepspeed", "slurm"] = "local"  # training stages (lapla.launch)
    launch: LaunchParams = LaunchParams()
    tracking_uri: str = "sqlite:///mlflow.db"  # MLFLOW_TRACKING_URI, when set, wins
    experiment: str = Field("lapla", min_length=1)
    data_dir: str = "data"
    reports_dir: str = "reports"


def section_model(name: str) -> type[Section]:
    """The Params model of stage ``name`` (``base`` or a module ``lapla.config.<name>``)."""
    if name == "base":
        return BaseParams
    try:
        module = importlib.import_module(f"lapla.config.{name}")
    except ModuleNotFoundError:
        raise ParamsError(f"no params section named '{name}' is known") from None
    return module.Params


def read_params(path: str | Path = PARAMS_FILE) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ParamsError(f"{path} is not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ParamsError(f"{path} must be a mapping of sections, got {type(data).__name__}")
    return data


def validate_section(name: str, raw) -> Section:
    """Validate one section's raw mapping; errors name ``name.key.path = value``."""
    model = section_model(name)
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ParamsError(f"{name} = {raw!r}: the section must be a mapping")
    try:
        return model.model_validate(raw)
    except ValidationError as e:
        lines = []
        for err in e.errors():
            key = ".".join([name, *(str(p) for p in err["loc"])])
            if err["type"] == "extra_forbidden":
                lines.append(f"{key}: unknown key (value {err['input']!r})")
            elif err["type"] == "missing":
                lines.append(f"{key}: required key is missing")
            elif isinstance(err.get("ctx", {}).get("error"), KeyValueError):
                kv = err["ctx"]["error"]
                lines.append(f"{key}.{kv.key} = {kv.value!r}: {kv.message}")
            elif not err["loc"]:
                lines.append(f"{key}: {err['msg']}")
            else:
                lines.append(f"{key} = {err['input']!r}: {err['msg']}")
        raise ParamsError("invalid params:\n  " + "\n  ".join(lines)) from None


def sections_or_exit(stage: str, *names: str, path: str | Path = PARAMS_FILE) -> tuple[Section, ...]:
    """The validated sections a stage reads, or exit code 2 with the message on stderr, before
    the stage computes or writes anything."""
    try:
        return tuple(load_section(name, path) for name in names)
    except ParamsError as e:
        print(f"{stage}: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def load_section(name: str, path: str | Path = PARAMS_FILE) -> Section:
    data = read_params(path)
    if name not in data:
        raise ParamsError(f"{path} has no '{name}' section")
    return validate_section(name, data[name])
