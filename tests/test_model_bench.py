"""The model benchmark CLI runs end to end on a tiny workload and writes well-formed rows."""

import json

from hnr_taichi.cli import bench_model


def test_bench_model_writes_json_rows(tmp_path, capsys):
    out = tmp_path / "rows.json"
    rc = bench_model.main(
        ["--quick", "--steps", "1", "--candidates", "1", "--dtypes", "fp32", "--out", str(out)]
    )
    assert rc == 0
    rows = json.loads(out.read_text())
    renders = [r for r in rows if r["op"] == "render_view"]
    assert {r["variant"] for r in renders} == {"exact", "cap8"}
    for r in renders:
        assert r["config"] == "small" and r["dtype"] == "fp32" and r["sizes"]["views"] == 12
        assert r["ms_per_view"] > 0 and r["n_samples"] > 0 and "mlp" in r["breakdown_ms_per_view"]
        assert "torch" in r["versions"]
    assert rows[0]["op"] == "matmul_2048" and rows[0]["gflops"]["fp32"] > 0
    assert "ms/view" in capsys.readouterr().out
