"""hnr-bench's subcommands: dispatch, the older --model / --decision spellings, errors."""

from __future__ import annotations

import pytest

from hnr_taichi.cli import bench


@pytest.mark.parametrize(
    ("argv", "prog"),
    [
        (["kernels", "--help"], "hnr-bench kernels"),
        (["--help"], "hnr-bench"),
        (["model", "--help"], "hnr-bench model"),
        (["--model", "--help"], "hnr-bench model"),
        (["decision", "--help"], "hnr-bench decision"),
        (["--decision", "--help"], "hnr-bench decision"),
    ],
)
def test_subcommands_dispatch(argv, prog, capsys):
    try:
        status = bench.main(argv)
    except SystemExit as exc:  # argparse's --help
        status = exc.code
    assert status == 0
    assert prog in capsys.readouterr().out


def test_kernel_options_without_a_subcommand_run_the_kernels(monkeypatch):
    import hnr_taichi.cli.bench_kernels as kernels

    seen = []
    monkeypatch.setattr(kernels, "main", lambda argv: seen.append(argv) or 0)
    assert bench.main(["--only", "knn", "--quick"]) == 0
    assert seen == [["--only", "knn", "--quick"]]


def test_unknown_subcommand_is_an_error(capsys):
    assert bench.main(["knn"]) == 2
    assert "expected a subcommand among ['decision', 'kernels', 'model'], got 'knn'" in (
        capsys.readouterr().err
    )
