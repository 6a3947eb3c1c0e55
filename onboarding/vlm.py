"""VLM back-ends for the linguistic memory: what answers the appendix prompt for 10 template views
(paper Sec. 3.1, app. A), selected by ``clon onboard --vlm SPEC``.

* ``qwen:HUB_ID_OR_DIR`` — Qwen2.5-VL through transformers, greedy decoding (the paper's setup).
* ``openai:URL#MODEL`` — any OpenAI-compatible chat-completions server (vLLM, Ollama, llama.cpp);
  URL is the API base, e.g. ``http://127.0.0.1:8000/v1``; images go as base64 PNG data URLs.
* ``json:FILE`` — phrases written by the user in the paper's LM-O format
  ``{"-1": ["object", "small object"], "0": [...], "1": [...]}``. Keys are matched in this order:
  ``"obj_000005"`` (the BOP obj_id, unambiguous), then ``"<i>"`` = the object's 0-based position in
  the set sorted by obj_id (the paper numbers LM-O's objects 0..7 this way). ``"-1"`` replaces the
  generic prompts. Phrases are used as written (no length limits: the user is the authority).
* ``fallback`` — no model (:func:`parse_vlm_spec` returns None): the dominant colour(s) of the
  templates, computed by :mod:`clon.onboarding.linguistic_memory`.

Every back-end has ``source`` (recorded in the memory) and ``check()`` (called before any rendering,
so a server that is down or a model that cannot load fails the run early).
"""

from __future__ import annotations

import base64
import json
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from clon.artifacts.manifest import GENERIC_OBJECT_ID
from clon.artifacts.object_set import ObjectInfo
from clon.errors import ClonError

VLM_IMAGE_SIDE = 336  # views are cropped to the object, padded square and resized to this side


class VLMError(ClonError):
    """A linguistic-memory back-end cannot be used (bad --vlm spec, server down, unreadable JSON phrases file)."""


class VLMBackend:
    """Something that answers the prompt for a list of RGB views."""

    source: str = ""

    def check(self) -> None:
        """Fail early (before rendering) if the backend cannot work."""

    def ask(self, images: list[np.ndarray], prompt: str) -> str:
        raise NotImplementedError


def _png_b64(img: np.ndarray) -> str:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
    if not ok:
        raise VLMError("could not PNG-encode a template view")
    return base64.b64encode(buf.tobytes()).decode("ascii")


class OpenAIBackend(VLMBackend):
    """OpenAI-compatible ``/chat/completions`` (temperature 0 = greedy), stdlib urllib only."""

    def __init__(self, base_url: str, model: str, timeout: float = 120.0, max_tokens: int = 128):
        if not base_url.startswith(("http://", "https://")):
            raise VLMError(f"--vlm openai:URL#MODEL: URL must start with http:// or https://, got '{base_url}'")
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.timeout = timeout
        self.max_tokens = max_tokens
        self.source = f"openai:{self.base_url}#{model}"

    @property
    def endpoint(self) -> str:
        return self.base_url if self.base_url.endswith("/chat/completions") else self.base_url + "/chat/completions"

    def check(self) -> None:
        # any HTTP answer (even 404) means a server is listening; only connection failures are fatal
        url = self.base_url.rsplit("/chat/completions", 1)[0] + "/models"
        try:
            urllib.request.urlopen(url, timeout=min(self.timeout, 10.0)).close()
        except urllib.error.HTTPError:
            pass
        except (urllib.error.URLError, OSError) as exc:
            raise VLMError(f"VLM server {self.base_url} is not reachable ({getattr(exc, 'reason', exc)}); "
                           "start it, fix --vlm openai:URL#MODEL, or use --vlm fallback") from exc

    def request_body(self, images: list[np.ndarray], prompt: str) -> dict:
        content = [{"type": "image_url", "image_url": {"url": f"data:image/png;base64,{_png_b64(im)}"}} for im in images]
        content.append({"type": "text", "text": prompt})
        return {"model": self.model, "messages": [{"role": "user", "content": content}],
                "temperature": 0.0, "top_p": 1.0, "max_tokens": self.max_tokens, "stream": False}

    def ask(self, images: list[np.ndarray], prompt: str) -> str:
        body = json.dumps(self.request_body(images, prompt)).encode()
        req = urllib.request.Request(self.endpoint, data=body, headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                payload = resp.read()
        except urllib.error.HTTPError as exc:
            detail = exc.read()[:300].decode(errors="replace")
            raise VLMError(f"VLM server {self.endpoint} answered HTTP {exc.code}: {detail}") from exc
        except (urllib.error.URLError, OSError) as exc:
            raise VLMError(f"VLM server {self.endpoint} is not reachable ({getattr(exc, 'reason', exc)})") from exc
        try:
            data = json.loads(payload)
            content = data["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError):
            return payload.decode(errors="replace")  # garbage: kept as the raw answer, parsed to nothing
        if isinstance(content, list):  # some servers return content parts
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        return content if isinstance(content, str) else json.dumps(content)


# The Qwen2-VL chat format, used when a tokenizer ships without a chat template.
_QWEN_SYSTEM = "You are a helpful assistant."


def qwen_chat_text(tokenizer, n_images: int, prompt: str) -> str:
    """Chat-formatted text with one ``<|vision_start|><|image_pad|><|vision_end|>`` per image."""
    content = [{"type": "image"} for _ in range(n_images)] + [{"type": "text", "text": prompt}]
    messages = [{"role": "user", "content": content}]
    if getattr(tokenizer, "chat_template", None):
        return tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    vision = "<|vision_start|><|image_pad|><|vision_end|>" * n_images
    return (f"<|im_start|>system\n{_QWEN_SYSTEM}<|im_end|>\n<|im_start|>user\n{vision}{prompt}<|im_end|>\n"
            "<|im_start|>assistant\n")


def expand_image_pads(text: str, tokens_per_image: list[int], pad: str = "<|image_pad|>") -> str:
    """Repeat the i-th image pad token to the number of merged patches of image i."""
    parts = text.split(pad)
    if len(parts) - 1 != len(tokens_per_image):
        raise VLMError(f"chat text has {len(parts) - 1} image pads for {len(tokens_per_image)} images")
    out = parts[0]
    for n, rest in zip(tokens_per_image, parts[1:]):
        out += pad * int(n) + rest
    return out


class QwenBackend(VLMBackend):
    """Qwen2.5-VL via transformers: tokenizer chat template + image processor (no torchvision needed)."""

    def __init__(self, model: str, max_new_tokens: int = 64, device: str = "cpu", image_side: int = VLM_IMAGE_SIDE):
        self.model_ref = model
        self.max_new_tokens = max_new_tokens
        self.device = device
        self.image_side = image_side
        self.source = f"qwen2.5-vl:{model}"
        self._loaded = None

    def check(self) -> None:
        self._load()

    def _load(self):
        if self._loaded is not None:
            return self._loaded
        try:
            import torch  # noqa: F401
            from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration, Qwen2VLImageProcessorPil
        except ImportError as exc:
            raise VLMError(f"--vlm qwen needs torch and transformers (pip install 'clon[offline]'): {exc}") from exc
        ref = self.model_ref
        local = Path(ref).expanduser()
        src = str(local) if local.exists() else ref
        try:
            tokenizer = AutoTokenizer.from_pretrained(src)
            image_processor = Qwen2VLImageProcessorPil.from_pretrained(src)
            model = Qwen2_5_VLForConditionalGeneration.from_pretrained(src, dtype="auto").to(self.device).eval()
        except (OSError, ValueError) as exc:
            raise VLMError(f"could not load Qwen2.5-VL from '{ref}' (a hub id or a local folder with "
                           f"config, weights, tokenizer and preprocessor_config.json): {exc}") from exc
        self._loaded = (tokenizer, image_processor, model)
        return self._loaded

    def build_inputs(self, images: list[np.ndarray], prompt: str) -> dict:
        tokenizer, image_processor, model = self._load()
        vis = image_processor(images=[np.asarray(im) for im in images], return_tensors="pt")
        merge = int(getattr(image_processor, "merge_size", 2))
        counts = [int(g.prod()) // (merge * merge) for g in vis["image_grid_thw"]]
        text = expand_image_pads(qwen_chat_text(tokenizer, len(images), prompt), counts)
        enc = tokenizer(text, return_tensors="pt")
        return {"input_ids": enc["input_ids"], "attention_mask": enc["attention_mask"],
                "pixel_values": vis["pixel_values"], "image_grid_thw": vis["image_grid_thw"]}

    def ask(self, images: list[np.ndarray], prompt: str) -> str:
        import torch

        tokenizer, _, model = self._load()
        inputs = {k: v.to(self.device) for k, v in self.build_inputs(images, prompt).items()}
        with torch.inference_mode():
            out = model.generate(**inputs, do_sample=False, max_new_tokens=self.max_new_tokens)
        new = out[0, inputs["input_ids"].shape[1]:]
        return tokenizer.decode(new, skip_special_tokens=True)


@dataclass
class JsonMemory:
    """User-written phrases (paper LM-O format); see the module docstring for the key rules."""

    path: Path
    data: dict

    @classmethod
    def read(cls, path: str | Path) -> "JsonMemory":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise VLMError(f"--vlm json: file not found: {path}") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise VLMError(f"--vlm json: could not parse {path}: {exc}") from exc
        if not isinstance(data, dict):
            raise VLMError(f"{path}: expected an object {{\"-1\": [...], \"0\": [...]}}, got {type(data).__name__}")
        for k, v in data.items():
            if not isinstance(v, list) or not v or not all(isinstance(p, str) and p.strip() for p in v):
                raise VLMError(f"{path}: key '{k}' must map to a non-empty list of non-empty strings")
        return cls(path, data)

    @property
    def source(self) -> str:
        return f"json:{self.path}"

    def check(self) -> None:
        """Nothing to probe: the file was validated by :meth:`read`, and ``onboard`` looks up every
        object's phrases before rendering (same contract as :meth:`VLMBackend.check`)."""

    def generic(self) -> tuple[str, ...] | None:
        v = self.data.get(str(GENERIC_OBJECT_ID))
        return tuple(v) if v else None

    def phrases_for(self, info: ObjectInfo, index: int) -> list[str]:
        for key in (f"obj_{info.obj_id:06d}", str(index)):
            if key in self.data:
                return [p.strip() for p in self.data[key]]
        raise VLMError(f"{self.path}: no phrases for object {info.obj_id} ({info.name}): "
                       f"expected key 'obj_{info.obj_id:06d}' or '{index}' (its position in the set)")


def parse_vlm_spec(spec: str | None):
    """``fallback`` | ``qwen:ID_OR_DIR`` | ``openai:URL#MODEL`` | ``json:FILE`` -> backend (None = fallback)."""
    if spec is None or spec in ("fallback", "colour", "color", "none"):
        return None
    kind, sep, rest = spec.partition(":")
    if not sep or not rest:
        raise VLMError(f"--vlm '{spec}': expected fallback, qwen:ID_OR_DIR, openai:URL#MODEL or json:FILE")
    if kind == "qwen":
        return QwenBackend(rest)
    if kind == "openai":
        url, hash_, model = rest.rpartition("#")
        if not hash_ or not url or not model:
            raise VLMError(f"--vlm '{spec}': expected openai:URL#MODEL, e.g. openai:http://127.0.0.1:8000/v1#Qwen/Qwen2.5-VL-7B-Instruct")
        return OpenAIBackend(url, model)
    if kind == "json":
        return JsonMemory.read(rest)
    raise VLMError(f"--vlm '{spec}': unknown backend '{kind}' (expected fallback, qwen, openai or json)")
