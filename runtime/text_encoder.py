"""SAM 3 text encoder without torch: the bundle's CLIP ``tokenizer.json`` + the ``sam3_text`` graph.

Used by ``pack_bundle`` to precompute every prompt and at run time to embed a new phrase.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from clon.artifacts.manifest import TEXT_LEN, TOKENIZER_MEMBER, BundleError
from clon.display import printable
from clon.errors import ClonError
from clon.runtime.onnx_proto import fields, varint


class TextInputError(ClonError):
    """Phrases that are not a list of strings, or a tokenizer that cannot be read or used."""


# Never turned into a TextInputError: the user's Ctrl-C and interpreter shutdown must go through.
_NOT_TOKENIZER_FAILURES = (KeyboardInterrupt, SystemExit, GeneratorExit)


@contextlib.contextmanager
def _held_stderr():
    """File descriptor 2 goes to a temp file for the block; what was written is passed on afterwards
    unless the block failed. Rust's panic hook writes its report (a backtrace under RUST_BACKTRACE) to
    fd 2 before PyO3 raises; the one-line TextInputError carries the panic's message instead."""
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to hold
        yield
        return
    failed = False
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield
        except BaseException as exc:
            failed = not isinstance(exc, _NOT_TOKENIZER_FAILURES)
            raise
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            if not failed:
                held.seek(0)
                data = held.read()
                while data:
                    data = data[os.write(2, data):]


def _tokenizer_call(what: str, fn, *args):
    """``fn(*args)`` with any failure of the native ``tokenizers`` library as one TextInputError.

    A Rust panic inside it (e.g. a ``Replace`` normalizer whose regex matches the empty string, or an
    unparsable ``precompiled_charsmap``) reaches Python as ``pyo3_runtime.PanicException``, a
    BaseException subclass that ``except Exception`` lets through; its other errors are bare Exceptions."""
    try:
        with _held_stderr():
            return fn(*args)
    except (TextInputError, *_NOT_TOKENIZER_FAILURES):
        raise
    except BaseException as exc:  # noqa: BLE001 (PyO3 panics are BaseExceptions; see above)
        first = (str(exc).strip().splitlines() or [""])[0]
        raise TextInputError(f"{what}: {type(exc).__name__}: {printable(first, 300)}") from exc


def load_tokenizer(source):
    """A ``tokenizers.Tokenizer`` from a path, JSON bytes/str, or an existing Tokenizer; pads/truncates to 32."""
    from tokenizers import Tokenizer

    if hasattr(source, "encode_batch"):
        tok = source
        where = "tokenizer"
    else:
        where = f"tokenizer {printable(str(source), 80)!r}"
        if isinstance(source, (bytes, bytearray)):
            try:
                text = bytes(source).decode("utf-8")
            except UnicodeDecodeError as exc:
                raise TextInputError(f"{where}: cannot be loaded (not UTF-8: {exc})") from exc
            tok = _tokenizer_call(f"{where}: cannot be loaded", Tokenizer.from_str, text)
        elif isinstance(source, str) and source.lstrip().startswith("{"):
            tok = _tokenizer_call(f"{where}: cannot be loaded", Tokenizer.from_str, source)
        else:
            tok = _tokenizer_call(f"{where}: cannot be loaded", Tokenizer.from_file, str(Path(source)))
    return _tokenizer_call(f"{where}: cannot be configured", _pad_and_truncate, tok)


def _pad_and_truncate(tok):
    """Every phrase becomes TEXT_LEN ids: the ``sam3_text`` graph's fixed input length."""
    pad = tok.padding or {}
    pad_id = pad.get("pad_id")
    pad_token = pad.get("pad_token")
    if pad_id is None:
        pad_token = "<|endoftext|>"
        pad_id = tok.token_to_id(pad_token)
        if pad_id is None:
            raise TextInputError("tokenizer: no padding configured and no <|endoftext|> token to pad with")
    tok.enable_padding(length=TEXT_LEN, pad_id=pad_id, pad_token=pad_token)
    tok.enable_truncation(max_length=TEXT_LEN)
    return tok


def check_phrases(phrases) -> list[str]:
    if isinstance(phrases, str):
        raise TextInputError(f"phrases: expected a list of strings, got one string {printable(phrases)!r}")
    phrases = list(phrases)
    for i, p in enumerate(phrases):
        if not isinstance(p, str):
            raise TextInputError(f"phrases[{i}]: expected a string, got {type(p).__name__}")
    return phrases


# ------------------------------------------------------------------ the text graph's embedding table
# ONNX protobuf field numbers (onnx/onnx.proto): ModelProto.graph 7; GraphProto.node 1, .initializer 5;
# NodeProto.input 1, .output 2, .op_type 4; TensorProto.dims 1, .name 8.
_ID_PASSTHROUGH = {"Reshape", "Cast", "Unsqueeze", "Squeeze", "Flatten", "Identity"}  # ops between input_ids and the Gather
_WEIGHT_PASSTHROUGH = {"Cast", "DequantizeLinear", "Identity"}  # ops between the table initializer and the Gather


def _strings(buf, span, want: int) -> list[str]:
    return [bytes(buf[v[0] : v[1]]).decode("utf-8", "replace") for k, w, v in fields(buf, *span, BundleError) if k == want and w == 2]


def _tensor_name_dims(buf, span) -> tuple[str, list[int]]:
    name, dims = "", []
    for k, w, v in fields(buf, *span, BundleError):
        if k == 8 and w == 2:
            name = bytes(buf[v[0] : v[1]]).decode("utf-8", "replace")
        elif k == 1 and w == 0:
            dims.append(v)
        elif k == 1 and w == 2:  # packed repeated int64
            i = v[0]
            while i < v[1]:
                d, i = varint(buf, i, BundleError)
                dims.append(d)
    return name, dims


def _graph_nodes_and_tables(path: Path) -> tuple[list[tuple[str, list[str], list[str]]], dict[str, list[int]]]:
    """(op_type, inputs, outputs) of every node and the dims of every initializer of an ONNX file,
    without the onnx package (an offline dependency) and without reading any weight."""
    nodes, tables = [], {}
    if path.stat().st_size == 0:
        return nodes, tables
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
        for k, w, graph in fields(buf, 0, len(buf), BundleError):
            if k != 7 or w != 2:
                continue
            for field, wire, v in fields(buf, *graph, BundleError):
                if field == 1 and wire == 2:
                    op = _strings(buf, v, 4)
                    nodes.append((op[0] if op else "", _strings(buf, v, 1), _strings(buf, v, 2)))
                elif field == 5 and wire == 2:
                    name, dims = _tensor_name_dims(buf, v)
                    tables[name] = dims
    return nodes, tables


def embedding_table_rows(graph_path) -> int | None:
    """Rows of the token-embedding table that ``input_ids`` index in a ``sam3_text`` graph: the Gather
    fed by ``input_ids`` (through shape-only ops) and the first dimension of its table initializer
    (through a Cast or DequantizeLinear at fp16/int8). None when the graph has no such Gather."""
    nodes, tables = _graph_nodes_and_tables(Path(graph_path))
    ids = {"input_ids"}
    changed = True
    while changed:  # the tensors that are input_ids reshaped or cast
        changed = False
        for op, ins, outs in nodes:
            if op in _ID_PASSTHROUGH and ins and ins[0] in ids and not ids.issuperset(outs):
                ids.update(outs)
                changed = True
    produced_by = {o: (op, ins) for op, ins, outs in nodes for o in outs}
    rows = []
    for op, ins, _ in nodes:
        if op == "Gather" and len(ins) >= 2 and ins[1] in ids:
            table = ins[0]
            src_op, src_ins = produced_by.get(table, ("", []))
            if table not in tables and src_op in _WEIGHT_PASSTHROUGH and src_ins:
                table = src_ins[0]
            if tables.get(table):
                rows.append(int(tables[table][0]))
    return min(rows) if rows else None


def check_token_ids(tokenizer, rows: int) -> None:
    """Refuse a tokenizer that can produce an id the text graph's embedding table (``rows`` rows) has no
    row for: its vocabulary (with added tokens) and its padding id. onnxruntime's Gather would
    otherwise fail mid-embedding with its own error."""
    vocab = _tokenizer_call("tokenizer: cannot list its vocabulary", tokenizer.get_vocab, True)
    pad_id = (tokenizer.padding or {}).get("pad_id")
    top_token, top_id = max(vocab.items(), key=lambda kv: kv[1], default=("", -1))
    if pad_id is not None and pad_id > top_id:
        top_token, top_id = "<padding>", int(pad_id)
    if top_id >= rows:
        raise TextInputError(f"tokenizer: token {printable(top_token, 40)!r} has id {top_id}, past the sam3_text "
                             f"embedding table ({rows} rows: ids 0..{rows - 1}); the tokenizer is not this text graph's")


class TextEncoder:
    """Phrases -> (features [P,32,D] float32, mask [P,32] int64), in batches of ``batch_size``.

    ``embedding_rows`` (the text graph's table size, ``embedding_table_rows(graph_path)``): when given, the
    tokenizer and every tokenized phrase are checked against it before the graph runs."""

    def __init__(self, session, tokenizer, batch_size: int = 64, embedding_rows: int | None = None):
        self.session = session
        self.tokenizer = load_tokenizer(tokenizer)
        self.batch_size = max(1, int(batch_size))
        self.embedding_rows = None if embedding_rows is None else int(embedding_rows)
        names = [i.name for i in session.get_inputs()]
        if names != ["input_ids", "attention_mask"]:
            raise TextInputError(f"sam3_text graph: expected inputs ['input_ids', 'attention_mask'], got {names}")
        if self.embedding_rows is not None:
            check_token_ids(self.tokenizer, self.embedding_rows)

    @classmethod
    def from_bundle(cls, bundle, session_options=None, batch_size: int = 64) -> "TextEncoder":
        from clon.runtime.sessions import bundle_session

        session = bundle_session(bundle, "sam3_text", session_options)
        rows = embedding_table_rows(bundle.graph_path("sam3_text"))
        return cls(session, bundle.member_bytes(TOKENIZER_MEMBER), batch_size, embedding_rows=rows)

    def tokenize(self, phrases) -> tuple[np.ndarray, np.ndarray]:
        phrases = check_phrases(phrases)
        if not phrases:
            return np.zeros((0, TEXT_LEN), np.int64), np.zeros((0, TEXT_LEN), np.int64)
        enc = _tokenizer_call("tokenizer: cannot encode the phrases", self.tokenizer.encode_batch, phrases)
        ids = np.array([e.ids for e in enc], np.int64)
        mask = np.array([e.attention_mask for e in enc], np.int64)
        if self.embedding_rows is not None and ids.size and int(ids.max()) >= self.embedding_rows:
            i = int(np.argmax(ids.max(axis=1)))  # e.g. a post-processor's special token outside the vocabulary
            raise TextInputError(f"phrases[{i}] {printable(phrases[i], 80)!r}: token id {int(ids[i].max())} is past the "
                                 f"sam3_text embedding table ({self.embedding_rows} rows: ids 0..{self.embedding_rows - 1})")
        return ids, mask

    def embed(self, phrases) -> tuple[np.ndarray, np.ndarray]:
        ids, mask = self.tokenize(phrases)
        if not len(ids):
            d = self.session.get_outputs()[0].shape[-1]
            return np.zeros((0, TEXT_LEN, d if isinstance(d, int) else 256), np.float32), mask
        feats = [
            self.session.run(["text_features"], {"input_ids": ids[s : s + self.batch_size],
                                                 "attention_mask": mask[s : s + self.batch_size]})[0]
            for s in range(0, len(ids), self.batch_size)
        ]
        return np.concatenate(feats).astype(np.float32), mask
