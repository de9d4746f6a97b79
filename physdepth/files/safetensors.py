"""Safetensors files: reading a header with its declared sizes checked before anything is loaded,
and writing tensors (with string metadata) atomically."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import torch

from physdepth.config import excerpt
from physdepth.errors import UserError
from physdepth.files.atomic import atomic_path

# Caps on what a weight file may declare. The largest preset (vitb32) holds 565 MiB of float32
# weights in 407 tensors, its largest tensor 31.5 MiB (decoder.up_convs.0.0.weight); the caps
# leave room for a larger timm encoder (model.encoder is any timm name) without letting a file
# ask for arbitrary memory.
MAX_TENSOR_BYTES = 256 << 20             # one tensor: 8x the largest of any preset
MAX_WEIGHTS_BYTES = 4 << 30              # a .safetensors: 7x the largest preset
SAFETENSORS_MAX_HEADER = 100_000_000     # safetensors' own limit on its JSON header
# bytes per element of each safetensors dtype
_ST_ITEMSIZE = {"BOOL": 1, "U8": 1, "I8": 1, "F8_E4M3": 1, "F8_E4M3FNUZ": 1, "F8_E5M2": 1,
                "F8_E5M2FNUZ": 1, "F8_E8M0": 1, "I16": 2, "U16": 2, "F16": 2, "BF16": 2,
                "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8, "C64": 8}


def write_safetensors(state: dict[str, torch.Tensor], path: str | os.PathLike,
                      metadata: dict[str, str] | None = None) -> Path:
    """Write a state dict (detached, on the CPU, contiguous) as safetensors, atomically."""
    from safetensors.torch import save_file
    path = Path(path)
    tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
    return path


def read_safetensors_header(path: str | Path, max_tensor: int = MAX_TENSOR_BYTES,
                            max_total: int = MAX_WEIGHTS_BYTES) -> tuple[dict[str, str], dict[str, Any]]:
    """(metadata, tensor entries) of a safetensors file, read from its header only.

    The format: 8 bytes little-endian header length, a JSON header {name: {dtype, shape,
    data_offsets}, "__metadata__": {str: str}}, then the data. Refuses (one-line UserError) a
    header that is malformed, a tensor whose shape x dtype disagrees with its byte range or is
    over `max_tensor`, a total over `max_total`, and data that does not end with the file."""
    path = Path(path)
    bad = f"{path}: not a readable safetensors file"
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(8)
            n = int.from_bytes(head, "little") if len(head) == 8 else -1
            if n < 2 or n > SAFETENSORS_MAX_HEADER or 8 + n > size:
                raise UserError(f"{bad} (header length {n} does not fit its {size} bytes)")
            raw = f.read(n)
    except OSError as exc:
        raise UserError(f"{bad} ({excerpt(str(exc), 120)})") from None
    try:
        header = json.loads(raw)
    except RecursionError:
        raise UserError(f"{bad} (its header nests too deeply)") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        raise UserError(f"{bad} (header is not JSON: {excerpt(str(exc), 120)})") from None
    if not isinstance(header, dict):
        raise UserError(f"{bad} (header is not a JSON object)")
    metadata = header.pop("__metadata__", None) or {}
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise UserError(f"{bad} (__metadata__ is not a mapping of strings)")
    total, end = 0, 0
    for name, entry in header.items():
        where = f"{path}: tensor {excerpt(repr(name), 80)}"
        try:
            dtype, shape, (begin, stop) = entry["dtype"], entry["shape"], entry["data_offsets"]
            itemsize = _ST_ITEMSIZE[dtype]
            # at most 32 dimensions: math.prod over a million huge ones would run for minutes
            if not all(isinstance(d, int) and d >= 0 for d in [*shape, begin, stop]) or stop < begin \
                    or len(shape) > 32:
                raise ValueError
        except (TypeError, KeyError, ValueError):
            raise UserError(f"{where}: malformed header entry (dtype / shape / data_offsets)") from None
        nbytes = math.prod(shape) * itemsize
        if nbytes != stop - begin:
            raise UserError(f"{where}: shape {excerpt(str(tuple(shape)), 80)} of {dtype} is {count_text(nbytes)} "
                            f"bytes, its data range {count_text(stop - begin)}: refused")
        if nbytes > max_tensor:
            raise UserError(f"{where}: {nbytes} bytes, over the cap of {max_tensor} for one tensor")
        total += nbytes
        end = max(end, stop)
    if total > max_total:
        raise UserError(f"{path}: tensors total {total} bytes, over the cap of {max_total}")
    if 8 + n + end != size:
        raise UserError(f"{bad} (its header declares {count_text(8 + n + end)} bytes, the file has {size}: "
                        "truncated or padded)")
    return metadata, header


def count_text(n: int) -> str:
    """A byte count for messages (str() refuses integers over 4300 digits)."""
    return str(n) if n < 10**30 else "over 10**30"
