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
    assert bench.main(argv) == 0  # --help
    assert prog in capsys.readouterr().out


def test_kernel_options_without_a_subcommand_run_the_kernels(monkeypatch):
    import hnr_taichi.cli.bench_kernels as kernels

    seen = []
    monkeypatch.setattr(kernels, "run", lambda cfg, argv: seen.append((cfg, argv)) or 0)
    assert bench.main(["--only", "knn", "--only", "composite", "--quick", "--threads", "1"]) == 0
    ((cfg, argv),) = seen
    assert isinstance(cfg, kernels.KernelBench) and cfg.only == ("knn", "composite")
    assert cfg.quick and cfg.threads == 1 and cfg.timed_repeats == 3
    assert cfg.parts == {"knn", "composite"}
    assert argv == ["--only", "knn", "--only", "composite", "--quick", "--threads", "1"]


@pytest.mark.parametrize(
    ("argv", "command", "options"),
    [
        ([], "kernels", []),
        (["--model", "--steps", "2"], "model", ["--steps", "2"]),
        (["decision", "--caps", "none"], "decision", ["--caps", "none"]),
        (["--decision", "--threads", "1"], "decision", ["--threads", "1"]),
    ],
)
def test_older_spellings_and_bare_options_reach_their_subcommand(argv, command, options):
    assert bench.subcommand_argv(argv) == [command, *options]


def test_documented_command_lines_parse():
    from hnr_taichi.cli import parse

    lines = [
        "kernels --threads 2 --repeats 5 --markdown BENCHMARKS.md --out outputs/bench_kernels.json",
        "--only knn --quick",
        "model --configs small,trained,paper --checkpoint assets/hnr/hnr_small.pt --threads 2 "
        "--repeats 3 --variants exact,cap8,ert,dense --out o.json --markdown o.md",
        "model --configs paper --threads 2 --repeats 7 --variants exact,cap8 --no-knn-peers",
        "decision --checkpoint assets/hnr/hnr_small_v3.pt --clip assets/clip/synthetic_clip_v2.pt "
        "--caps none --densest 16 --repeats 5 --threads 2 --depth-resolution 12",
        "decision --repeats 5 --caps none --densest 16,8 --threads 2",
    ]
    for line in lines:
        cfg = parse(bench.COMMANDS, bench.subcommand_argv(line.split()), prog="hnr-bench")
        assert type(cfg) is bench.COMMANDS[bench.subcommand_argv(line.split())[0]]
    cfg = parse(bench.COMMANDS, ["model", "--no-knn-peers", "--quick"], prog="hnr-bench")
    assert not cfg.knn_peers and cfg.config_names == ["small"] and cfg.timed_repeats == 1
    cfg = parse(bench.COMMANDS, ["decision", "--densest", ""], prog="hnr-bench")
    assert cfg.selections == [("first", None), ("first", 16), ("first", 8)]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--threads", "0"], "--threads: expected an int >= 1, got 0"),
        (["model", "--variants", "exact,fast"], "--variants: expected a comma list of"),
        (["model", "--configs", "trained"], "--checkpoint: expected exactly when --configs"),
        (["model", "--ert-threshold", "1.5"], "--ert-threshold: expected a value in (0, 1)"),
        (["decision", "--caps", "0"], "--caps: expected 'none' or ints >= 1, got '0'"),
        (["decision", "--dtypes", "fp16"], "--dtypes: expected a comma list of fp32, bf16"),
    ],
)
def test_bad_values_are_one_line_and_status_2(argv, message, capsys):
    assert bench.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hnr-bench: error:") and message in err and "\n" not in err


def test_unknown_subcommand_is_an_error(capsys):
    assert bench.main(["knn"]) == 2
    assert "expected a subcommand among ['decision', 'kernels', 'model'], got 'knn'" in (
        capsys.readouterr().err
    )
