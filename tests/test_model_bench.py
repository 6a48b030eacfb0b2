"""The model benchmark CLI runs end to end on a tiny workload and writes well-formed rows."""

import json

import pytest

from hnr_taichi.cli import bench_model

TINY = ["--quick", "--steps", "1", "--candidates", "1", "--dtypes", "fp32"]


def test_bench_model_writes_json_rows(tmp_path, capsys):
    out = tmp_path / "rows.json"
    rc = bench_model.main([*TINY, "--no-knn-peers", "--out", str(out)])
    assert rc == 0
    rows = json.loads(out.read_text())
    renders = [r for r in rows if r["op"] == "render_view"]
    assert {r["variant"] for r in renders} == {"exact", "cap8", "ert"}
    for r in renders:
        assert r["config"] == "small" and r["dtype"] == "fp32" and r["sizes"]["views"] == 12
        assert r["ms_per_view"] > 0 and r["n_samples"] > 0 and "mlp" in r["breakdown_ms_per_view"]
        assert "torch" in r["versions"]
    assert not [r for r in rows if r["op"] == "knn_view"]
    assert rows[0]["op"] == "matmul_2048" and rows[0]["gflops"]["fp32"] > 0
    assert "ms/view" in capsys.readouterr().out
    assert not [r for r in rows if r["op"] == "train_step"]  # only with --train-step


def test_bench_model_training_step_row(tmp_path, capsys):
    out, md = tmp_path / "rows.json", tmp_path / "bench.md"
    argv = [*TINY, "--variants", "exact", "--no-knn-peers", "--train-step"]
    assert bench_model.main([*argv, "--out", str(out), "--markdown", str(md)]) == 0
    rows = json.loads(out.read_text())
    (train,) = [r for r in rows if r["op"] == "train_step"]
    (exact,) = [r for r in rows if r["op"] == "render_view"]
    assert train["config"] == "small" and train["ms_per_view"] > 0
    assert train["samples_per_ray"] == pytest.approx(exact["samples_per_ray"])
    assert "forward + backward" in capsys.readouterr().out
    assert "| small |" in md.read_text().split("Training steps")[1]


def test_bench_model_neighbor_search_ert_and_markdown(tmp_path, capsys):
    out, md = tmp_path / "rows.json", tmp_path / "bench.md"
    argv = [*TINY, "--variants", "ert,exact", "--out", str(out), "--markdown", str(md)]
    assert bench_model.main(argv) == 0
    rows = json.loads(out.read_text())
    renders = {r["variant"]: r for r in rows if r["op"] == "render_view"}
    assert list(renders) == ["exact", "ert"]  # exact runs first: ert is compared with it
    exact, ert = renders["exact"], renders["ert"]
    assert 0 < ert["samples_per_ray"] <= ert["kept_samples_per_ray"]
    assert ert["kept_samples_per_ray"] == pytest.approx(exact["samples_per_ray"])
    assert ert["cos_to_exact"]["views"]["min"] > 0.999 and ert["ert_threshold"] == 1e-3

    knn = {r["method"].split()[0]: r for r in rows if r["op"] == "knn_view"}
    assert set(knn) == {"hnr_taichi", "scipy", "sklearn"}
    for r in knn.values():
        # the same queries as the exact render: its kept samples, K and R of the config
        assert r["sizes"]["n_queries"] == exact["n_samples"] > 0 and r["sizes"]["k"] == 4
        assert r["agree"]["sets"] >= 0.999 and r["agree"]["ties_aside"] >= 0.999
        assert r["query_ms_per_view"] > 0 and r["build_ms"] > 0
        render = r["render_ms_per_view"]["fp32"]
        knn_stage = exact["breakdown_ms_per_view"]["knn"]
        assert render == pytest.approx(exact["ms_per_view"] - knn_stage + r["query_ms_per_view"])
        assert r["render_ratio_to_ours"]["fp32"] == pytest.approx(render / exact["ms_per_view"])
    assert knn["hnr_taichi"]["query_ratio_to_ours"] == 1.0

    text = md.read_text()
    assert "| config | dtype | variant | ms/view |" in text
    assert "| small | fp32 | ert |" in text and "| scipy cKDTree |" in text
    assert "sklearn NearestNeighbors" in text and text.rstrip().splitlines()[-1].startswith(
        "Roofline"
    )
    printed = capsys.readouterr().out
    assert "neighbour search" in printed and "cos(ert, exact)" in printed


def test_bench_decision_breaks_a_decision_down(tmp_path, capsys):
    from hnr_taichi.cli import bench_decision

    out = tmp_path / "decision.json"
    argv = ["--observed", "2", "--candidates", "1", "--depth-resolution", "4", "--repeats", "1"]
    argv += ["--caps", "none,8", "--densest", "4", "--dtypes", "fp32", "--threads", "1"]
    argv += ["--out", str(out)]
    assert bench_decision.main(argv) == 0
    report = json.loads(out.read_text())
    assert report["predicted_views"] == 12 and report["n_features"] == 2 * 12 * 49
    exact, capped, densest = report["rows"]
    assert exact["cap"] is None and capped["cap"] == 8 and capped["selection"] == "first"
    assert densest["cap"] == 4 and densest["selection"] == "densest"
    # the exact fp32 row is the reference render itself
    assert exact["view_cos_to_exact_fp32_min"] > 0.9999 and exact["depth_mean_abs_diff_m"] < 1e-4
    assert "rgbd/select" in densest["stages_ms"]
    for row in (exact, capped, densest):
        assert row["ms_per_decision"] > 0
        assert {"mlp", "knn", "rgbd/mlp", "rgbd/knn", "pano_encoder", "waypoints"} <= set(
            row["stages_ms"]
        )
    assert "ms per decision" in capsys.readouterr().out
    assert bench_decision.main(["--caps", "zero"]) == 2
