"""hnr_taichi.provenance: versions, git revision, a run folder's files and the one resume rule
(also as policy training and vln-train apply it)."""

from __future__ import annotations

import dataclasses
import json
import sys

import pytest
import torch

from hnr_taichi import provenance
from hnr_taichi.provenance import git_revision, read_versions, resume_checkpoint, write_run_files


def test_versions_name_python_torch_and_the_package():
    versions = read_versions()
    assert versions["torch"] == torch.__version__ and versions["hnr_taichi"]
    assert {"python", "platform", "numpy"} <= set(versions)


def test_git_revision_fails_quietly_outside_a_repository(tmp_path):
    assert git_revision(tmp_path) is None


def test_git_revision_parses_and_checks_the_repository(monkeypatch, tmp_path):
    class _Result:
        def __init__(self, stdout: str, returncode: int = 0) -> None:
            self.stdout, self.returncode = stdout, returncode

    package_root = provenance._PACKAGE_DIR.parent
    monkeypatch.setattr(
        provenance.subprocess, "run", lambda *a, **k: _Result(f"{package_root}\nabc123\n")
    )
    assert git_revision() == "abc123"
    monkeypatch.setattr(
        provenance.subprocess, "run", lambda *a, **k: _Result(f"{tmp_path}\ndef456\n")
    )
    assert git_revision() is None  # installed inside another repository
    monkeypatch.setattr(provenance.subprocess, "run", lambda *a, **k: _Result("", 128))
    assert git_revision() is None


@dataclasses.dataclass(frozen=True)
class _Config:
    steps: int = 3  # a number
    out: str = "runs/x"  # a path


def test_run_files_hold_the_config_and_the_provenance(tmp_path):
    run = tmp_path / "new" / "run"
    config_path, versions_path = write_run_files(run, _Config(), world_size=2)
    assert json.loads(config_path.read_text()) == {"steps": 3, "out": "runs/x"}
    info = json.loads(versions_path.read_text())
    assert info["versions"] == json.loads(json.dumps(read_versions()))
    assert "git_revision" in info and info["argv"] == sys.argv
    assert info["torch_threads"] == torch.get_num_threads() and info["world_size"] == 2
    assert versions_path == run / "versions.json" and config_path == run / "config.json"
    write_run_files(run, {"nested": {"path": tmp_path}})  # a dict; a Path is written as str
    assert json.loads(config_path.read_text()) == {"nested": {"path": str(tmp_path)}}
    with pytest.raises(TypeError, match="config"):
        write_run_files(run, [1, 2])


def test_resume_rule(tmp_path):
    ckpt = tmp_path / "checkpoint.pt"
    with pytest.raises(FileNotFoundError, match="resume") as info:
        resume_checkpoint(ckpt, True)
    assert str(ckpt) in str(info.value)
    assert resume_checkpoint(ckpt, None) is None and resume_checkpoint(ckpt, False) is None
    ckpt.write_bytes(b"x")
    assert resume_checkpoint(ckpt, True) == ckpt == resume_checkpoint(str(ckpt), None)
    assert resume_checkpoint(ckpt, False) is None
    with pytest.raises(TypeError, match="resume"):
        resume_checkpoint(ckpt, "yes")


def test_explicit_policy_resume_without_a_checkpoint_is_an_error(tmp_path, capsys):
    from vln_policy.cli.train import main
    from vln_policy.train import PolicyTrainConfig, train_policy

    missing = tmp_path / "run" / "checkpoint.pt"
    with pytest.raises(FileNotFoundError, match="resume") as info:
        train_policy(PolicyTrainConfig(out=str(tmp_path / "run"), resume=True))
    assert str(missing) in str(info.value)
    assert main(["policy", "--out", str(tmp_path / "run"), "--resume"]) == 1  # job could not run
    assert str(missing) in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # refused before anything is written
