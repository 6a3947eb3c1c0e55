"""The stage-by-stage memory probe runs the real detector and charges memory to the runtime's stages."""

import json

from clon.benchmarks.latency import stage_memory


def test_every_stage_is_seen_and_the_wrappers_are_removed(tiny_models, tiny_export, tmp_path, capsys):
    from clon.benchmarks.latency.synthetic import write_bench_bundle
    from clon.export.graphs import preprocessing_metadata
    from clon.runtime import proposals

    sam3, dino = tiny_models
    bundle = write_bench_bundle(tmp_path / "b.clon", tiny_export.graphs, tiny_export.tokenizer, 2,
                                {"sam3": sam3.info, "dinov3": dino.info}, preprocessing_metadata(sam3, dino), "fp32")
    original = proposals.Sam3Proposer.encode_image
    out = tmp_path / "mem.json"
    assert stage_memory.main(["--bundle", str(bundle), "--image", "noise", "--threshold", "0.0", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    (image,) = res["images"]
    assert image["kept_queries"] > 0 and image["counts"]["proposals"] == image["kept_queries"]
    assert {"vision", "decoder", "mask", "upsample", "nms", "descriptor"} <= set(image["peak_gb"])
    assert all(v >= res["rss_start_gb"] > 0 for v in image["peak_gb"].values())
    assert proposals.Sam3Proposer.encode_image is original
    assert "RANDOM WEIGHTS" in capsys.readouterr().out


def test_a_bad_bundle_or_threshold_is_one_line(tmp_path, capsys):
    bad = tmp_path / "not-a-bundle.clon"
    bad.write_bytes(b"garbage")
    assert stage_memory.main(["--bundle", str(bad)]) == 2
    assert stage_memory.main(["--bundle", str(bad), "--threshold", "1.5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("stage_memory: ") for line in err)
    assert "score_threshold must be in [0, 1], got 1.5" in err[1]
