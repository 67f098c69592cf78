"""WORKDIR/metrics.jsonl: records survive a write cut short."""

from sgf_jax.training.metrics import MetricsWriter, read_metrics


def test_a_cut_short_line_is_skipped_and_the_resumed_run_writes_on_new_lines(tmp_path, caplog):
    w = MetricsWriter(tmp_path)
    w.write(1, {"loss": 0.5})
    with (tmp_path / "metrics.jsonl").open("a") as f:
        f.write('{"step": 2, "split": "tr')  # the run was killed inside this write
    w = MetricsWriter(tmp_path)  # the resumed run
    w.write(2, {"loss": 0.25})
    with caplog.at_level("WARNING"):
        records = read_metrics(tmp_path)
    assert [(r["step"], r["loss"]) for r in records] == [(1, 0.5), (2, 0.25)]
    assert "metrics.jsonl line 2" in caplog.text
    MetricsWriter(tmp_path)  # a whole last line is left as it is
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 3
