"""The session interface the runtime calls (the signature getters of ``onnxruntime.InferenceSession``),
for engines that are not onnxruntime's: OpenVINO (``openvino_engine``) and the benchmark's torch
modules. Standard library only, so every engine module can build on it without importing another."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class NodeArg:
    """What the runtime reads of ``onnxruntime.NodeArg`` (name, shape: ints or dim names/None, type string),
    for sessions that are not onnxruntime's (OpenVINO, the benchmark's torch modules)."""

    name: str
    shape: list
    type: str


@dataclass(frozen=True)
class ModelMeta:
    custom_metadata_map: dict


class SessionLike:
    """The signature getters of ``onnxruntime.InferenceSession`` the runtime calls, over ``_inputs``,
    ``_outputs`` (NodeArg lists) and ``_meta`` set by the subclass; it adds ``run`` and ``get_providers``."""

    _inputs: list[NodeArg]
    _outputs: list[NodeArg]
    _meta: ModelMeta

    def get_inputs(self) -> list[NodeArg]:
        return list(self._inputs)

    def get_outputs(self) -> list[NodeArg]:
        return list(self._outputs)

    def get_modelmeta(self) -> ModelMeta:
        return self._meta
