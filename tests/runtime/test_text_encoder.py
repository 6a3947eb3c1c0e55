"""Torch-free text encoder: bundle tokenizer.json + sam3_text graph reproduce transformers."""

from __future__ import annotations

import numpy as np
import pytest

from clon.runtime.text_encoder import TEXT_LEN, TextEncoder, TextInputError, load_tokenizer


@pytest.fixture(scope="module")
def encoder(tiny_export, tiny_sessions):
    return TextEncoder(tiny_sessions["sam3_text"], tiny_export.tokenizer, batch_size=2)


def test_embed_matches_transformers_on_a_padded_batch(encoder, tiny_models):
    import torch

    sam3 = tiny_models[0].model
    phrases = ["object", "small object", "red metal screw with hex head", "a", "blue plastic cup"]
    feats, mask = encoder.embed(phrases)  # batch_size 2: three ORT calls, the last one of 1
    assert feats.shape == (5, TEXT_LEN, 256) and feats.dtype == np.float32 and mask.dtype == np.int64
    assert len(set(mask.sum(1).tolist())) == 5
    with torch.no_grad():
        ref = sam3.text_projection(sam3.text_encoder(input_ids=torch.from_numpy(encoder.tokenize(phrases)[0]),
                                                     attention_mask=torch.from_numpy(mask)).last_hidden_state).numpy()
    np.testing.assert_allclose(feats, ref, atol=1e-4 * np.ptp(ref), rtol=0)
    one, _ = encoder.embed(["red metal screw with hex head"])
    np.testing.assert_allclose(one[0], feats[2], atol=1e-5)


def test_tokenizer_frames_pads_and_truncates_like_the_processor(encoder, tiny_models):
    ids, mask = encoder.tokenize(["duck", " ".join(["bolt"] * 50), ""])
    assert ids.shape == (3, TEXT_LEN)
    assert ids[0, 0] == encoder.tokenizer.token_to_id("<|startoftext|>")
    n = int(mask[0].sum())
    assert ids[0, n - 1] == encoder.tokenizer.token_to_id("<|endoftext|>") and mask[0, n:].sum() == 0
    assert mask[1].sum() == TEXT_LEN  # truncated to 32 with the end token kept
    assert ids[1, -1] == encoder.tokenizer.token_to_id("<|endoftext|>")
    assert mask[2].sum() == 2  # empty phrase: start + end
    ref = tiny_models[0].tokenizer.encode("duck")
    assert ids[0].tolist() == ref.ids


def test_bad_phrases_are_refused(encoder):
    with pytest.raises(TextInputError, match="one string"):
        encoder.embed("object")
    with pytest.raises(TextInputError, match=r"phrases\[1\]"):
        encoder.embed(["object", 3])
    f, m = encoder.embed([])
    assert f.shape == (0, TEXT_LEN, 256) and m.shape == (0, TEXT_LEN)


def test_bad_tokenizer_file_is_refused(tmp_path, tiny_sessions):
    bad = tmp_path / "tokenizer.json"
    bad.write_text("{not json")
    with pytest.raises(TextInputError, match="tokenizer"):
        TextEncoder(tiny_sessions["sam3_text"], bad)


# ------------------------------------------------------------------ crafted tokenizer.json files
def _crafted(tiny_export, tmp_path, edit):
    """The test tokenizer.json with ``edit(dict)`` applied, written to ``tmp_path``."""
    import json

    d = json.loads(tiny_export.tokenizer.read_text())
    edit(d)
    out = tmp_path / "tokenizer.json"
    out.write_text(json.dumps(d))
    return out


def _renumber(d, token="Q", token_id=400):
    """The BPE vocabulary maps ``token`` (a single byte-level symbol, never merged away) to ``token_id``."""
    d["model"]["vocab"][token] = token_id


def test_embedding_table_rows_are_read_from_the_text_graph(tiny_export, tiny_models, tmp_path):
    from clon.export.quantize import convert_graph
    from clon.runtime.text_encoder import embedding_table_rows

    rows = embedding_table_rows(tiny_export.graphs["sam3_text"])
    assert rows == tiny_models[0].model.config.text_config.vocab_size  # the torch model's table, read from the ONNX file
    for precision in ("fp16", "int8"):  # the table behind a Cast / as converted
        assert embedding_table_rows(convert_graph(tiny_export.graphs["sam3_text"], tmp_path / f"{precision}.onnx", precision)) == rows
    assert embedding_table_rows(tiny_export.graphs["sam3_decoder"]) is None  # no input_ids Gather: nothing to check


def test_tokenizer_ids_past_the_embedding_table_are_refused_before_the_graph_runs(tiny_export, tiny_sessions, tmp_path):
    from clon.runtime.text_encoder import embedding_table_rows

    rows = embedding_table_rows(tiny_export.graphs["sam3_text"])
    session = tiny_sessions["sam3_text"]
    TextEncoder(session, tiny_export.tokenizer, embedding_rows=rows)  # the exported tokenizer fits its graph
    crafted = _crafted(tiny_export, tmp_path, lambda d: _renumber(d, "Q", rows + 82))
    want = rf"token 'Q' has id {rows + 82}, past the sam3_text embedding table \({rows} rows: ids 0\.\.{rows - 1}\)"
    with pytest.raises(TextInputError, match=want):
        TextEncoder(session, crafted, embedding_rows=rows)
    # without the check, onnxruntime's Gather is what would meet the id (its own error, mid-embedding)
    unchecked = TextEncoder(session, crafted)
    with pytest.raises(Exception, match="(?i)gather|indices|out of"):
        unchecked.embed(["a Q"])


def test_a_post_processor_id_past_the_table_is_refused_when_tokenizing(tiny_export, tiny_sessions, tmp_path):
    """Template special-token ids are not in the vocabulary: they are caught on the encoded ids."""
    from clon.runtime.text_encoder import embedding_table_rows

    rows = embedding_table_rows(tiny_export.graphs["sam3_text"])

    def edit(d):
        d["post_processor"]["special_tokens"]["<|endoftext|>"]["ids"] = [rows + 5]

    enc = TextEncoder(tiny_sessions["sam3_text"], _crafted(tiny_export, tmp_path, edit), embedding_rows=rows)
    with pytest.raises(TextInputError, match=rf"phrases\[0\] 'red disc': token id {rows + 5} is past .*\({rows} rows"):
        enc.embed(["red disc"])


def test_a_tokenizer_panic_at_load_is_a_text_input_error(tiny_export, tmp_path, capfd):
    """An unparsable precompiled_charsmap makes the Rust library panic inside ``from_str``: PyO3 raises
    pyo3_runtime.PanicException, a BaseException that ``except Exception`` would miss."""
    from tokenizers import Tokenizer

    crafted = _crafted(tiny_export, tmp_path, lambda d: d.update(normalizer={"type": "Precompiled", "precompiled_charsmap": ""}))
    with pytest.raises(BaseException) as raw:
        Tokenizer.from_file(str(crafted))
    assert not isinstance(raw.value, Exception) and type(raw.value).__name__ == "PanicException"  # the real case
    capfd.readouterr()
    with pytest.raises(TextInputError, match=r"cannot be loaded: PanicException: .*precompiled_charsmap") as err:
        load_tokenizer(crafted)
    assert "\n" not in str(err.value)
    with pytest.raises(TextInputError, match="PanicException"):
        load_tokenizer(crafted.read_bytes())  # the bundle member's bytes: same refusal
    assert "panicked" not in capfd.readouterr().err


def test_a_tokenizer_regex_that_panics_when_encoding_is_a_text_input_error(tiny_export, tiny_sessions, tmp_path, capfd):
    """A Replace normalizer whose regex matches the empty string panics in tokenizers 0.23 on encode
    (index out of bounds): refused by name, and Rust's panic report (a backtrace under RUST_BACKTRACE)
    does not reach the terminal."""
    from tokenizers import Tokenizer

    crafted = _crafted(tiny_export, tmp_path, lambda d: d.update(
        normalizer={"type": "Replace", "pattern": {"Regex": "\\b"}, "content": "xx"}))
    with pytest.raises(BaseException) as raw:
        Tokenizer.from_file(str(crafted)).encode("red disc")
    assert not isinstance(raw.value, Exception)  # PanicException: ``except Exception`` misses it
    assert "panicked" in capfd.readouterr().err  # what the library prints on its own
    enc = TextEncoder(tiny_sessions["sam3_text"], crafted)  # loads fine: the panic comes with the first phrase
    with pytest.raises(TextInputError, match=r"tokenizer: cannot encode the phrases: PanicException: ") as err:
        enc.embed(["red disc"])
    assert "\n" not in str(err.value)
    assert "panicked" not in capfd.readouterr().err


def test_stderr_written_during_a_good_tokenizer_call_still_arrives(capfd):
    """stderr is held only to drop a panic report: a call that succeeds passes its output on."""
    import os

    from clon.runtime.text_encoder import _tokenizer_call

    def noisy():
        os.write(2, b"kept\n")
        return 7

    assert _tokenizer_call("x", noisy) == 7
    assert capfd.readouterr().err == "kept\n"


def test_interrupts_pass_through_the_tokenizer_guard():
    """Ctrl-C and interpreter exit are not tokenizer failures; any other BaseException is."""

    class Native(BaseException):  # what a PyO3 panic looks like to Python
        pass

    def stand_in(raised):
        class Tok:
            encode_batch = None  # looks like a Tokenizer to load_tokenizer

            @property
            def padding(self):
                raise raised

        return Tok()

    for raised in (KeyboardInterrupt(), SystemExit(3), GeneratorExit()):
        with pytest.raises(type(raised)):
            load_tokenizer(stand_in(raised))
    with pytest.raises(TextInputError, match="cannot be configured: Native: boom"):
        load_tokenizer(stand_in(Native("boom\nsecond line")))
