"""params.yaml validation: every kind of bad value is reported with its full key path and value,
and the extract entry point refuses to start (exit 2, nothing created)."""

from __future__ import annotations

import subprocess
import sys

import pydantic
import pytest
import yaml
from conftest import REPO, repo_params, tiny_params, write_params

from lapla.config import (
    BaseParams,
    ParamsError,
    load_section,
    read_params,
    validate_section,
)
from lapla.config.extract import Params as ExtractParams


def extract_error(mutate) -> str:
    """Mutate a copy of the repo's extract section, validate it, return the ParamsError message."""
    params = repo_params()
    mutate(params["extract"])
    with pytest.raises(ParamsError) as info:
        validate_section("extract", params["extract"])
    return str(info.value)


def test_repo_params_are_valid_and_shrink():
    base, extract = load_section("base", REPO / "params.yaml"), load_section("extract", REPO / "params.yaml")
    assert isinstance(base, BaseParams) and isinstance(extract, ExtractParams)
    assert [c.name for c in extract.cameras] == ["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK"]
    tiny = validate_section("extract", tiny_params()["extract"])
    assert (
        tiny.metadrive.train_maps,
        tiny.metadrive.val_maps,
        tiny.metadrive.episode_seconds,
        tiny.metadrive.map_blocks,
        tiny.bicycle.trajectories,
    ) == (1, 1, 8, 2, 50)
    assert tiny.layout == extract.layout  # only the named knobs shrink


def test_wrong_type():
    msg = extract_error(lambda e: e["metadrive"].update(train_maps="many"))
    assert "extract.metadrive.train_maps" in msg and "'many'" in msg
    assert "integer" in msg


def test_out_of_range():
    msg = extract_error(lambda e: e["metadrive"].update(traffic_density=1.5))
    assert "extract.metadrive.traffic_density = 1.5" in msg
    assert "less than or equal to 1" in msg


def test_unknown_key():
    msg = extract_error(lambda e: e["metadrive"].update(colour="red"))
    assert "extract.metadrive.colour" in msg and "'red'" in msg and "unknown key" in msg


def test_unknown_nested_key_in_camera():
    msg = extract_error(lambda e: e["cameras"][2].update(zoom=3))
    assert "extract.cameras.2.zoom" in msg and "3" in msg and "unknown key" in msg


def test_bad_camera_value_names_index():
    msg = extract_error(lambda e: e["cameras"][1].update(fov_deg=200))
    assert "extract.cameras.1.fov_deg = 200" in msg


def test_several_errors_reported_together():
    def mutate(e):
        e["metadrive"]["traffic_density"] = 1.5
        e["bicycle"]["val_share"] = 1.0

    msg = extract_error(mutate)
    assert "extract.metadrive.traffic_density = 1.5" in msg and "extract.bicycle.val_share = 1.0" in msg


def test_duplicate_camera_names():
    msg = extract_error(lambda e: e["cameras"][1].update(name="CAM_FRONT"))
    assert "camera names must be unique" in msg
    assert msg.count("'CAM_FRONT'") == 2  # the offending names are shown


def test_duplicate_camera_names_names_full_key_path():
    msg = extract_error(lambda e: e["cameras"][1].update(name="CAM_FRONT"))
    assert "extract.cameras" in msg


def test_missing_required_cameras():
    msg = extract_error(lambda e: e.pop("cameras"))
    assert "extract.cameras: required key is missing" in msg


def test_empty_cameras():
    msg = extract_error(lambda e: e.update(cameras=[]))
    assert "extract.cameras = []" in msg


def test_nuscenes_without_dataroot():
    msg = extract_error(lambda e: e.update(source="nuscenes"))
    assert "nuscenes.dataroot is not set" in msg


def test_nuscenes_without_dataroot_names_full_key_path_and_value():
    msg = extract_error(lambda e: e.update(source="nuscenes"))
    assert "extract.nuscenes.dataroot = None" in msg


def test_nuscenes_with_dataroot_is_valid(tmp_path):
    params = repo_params()
    params["extract"].update(source="nuscenes")
    params["extract"]["nuscenes"].update(dataroot=str(tmp_path), version="v1.0-mini")
    assert validate_section("extract", params["extract"]).nuscenes.dataroot == str(tmp_path)


def test_bad_literal():
    msg = extract_error(lambda e: e.update(source="carla"))
    assert "extract.source = 'carla'" in msg


def test_non_mapping_section():
    with pytest.raises(ParamsError, match=r"extract = \[1, 2\]: the section must be a mapping"):
        validate_section("extract", [1, 2])


def test_non_mapping_subsection():
    msg = extract_error(lambda e: e.update(metadrive=5))
    assert "extract.metadrive = 5" in msg


def test_empty_base_section_takes_defaults():
    assert validate_section("base", None) == BaseParams()


def test_invalid_yaml(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("extract: {source: metadrive\nbase: [")
    with pytest.raises(ParamsError, match="is not valid YAML"):
        read_params(path)


def test_yaml_not_a_mapping(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("- a\n- b\n")
    with pytest.raises(ParamsError, match="must be a mapping of sections, got list"):
        read_params(path)


def test_missing_file(tmp_path):
    with pytest.raises(ParamsError, match="does not exist") as info:
        load_section("extract", tmp_path / "nope.yaml")
    assert "nope.yaml" in str(info.value)


def test_missing_section(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump({"base": {}}))
    with pytest.raises(ParamsError, match="has no 'extract' section"):
        load_section("extract", path)


def test_sections_are_frozen():
    extract = validate_section("extract", repo_params()["extract"])
    with pytest.raises(pydantic.ValidationError, match="frozen"):
        extract.shard_frames = 3


def test_entry_point_rejects_bad_params_and_creates_nothing(tmp_path):
    params = tiny_params()
    params["extract"]["metadrive"]["traffic_density"] = 1.5
    write_params(tmp_path, params)
    before = sorted(p.name for p in tmp_path.iterdir())
    proc = subprocess.run(
        [sys.executable, str(REPO / "pipeline" / "extract.py")],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert "extract.metadrive.traffic_density" in proc.stderr and "1.5" in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == before == ["params.yaml"]
    assert not (tmp_path / "data").exists() and not (tmp_path / "mlflow.db").exists()
    assert not (tmp_path / "reports").exists() and not (tmp_path / "mlartifacts").exists()


def test_entry_point_missing_params_file(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(REPO / "pipeline" / "extract.py")],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "params.yaml does not exist" in proc.stderr
    assert list(tmp_path.iterdir()) == []
