#!/usr/bin/env python3
"""Converts a PyTorch checkpoint in the legacy (pre-1.6, non-zip) serialization to safetensors,
with NumPy only: no torch on the machine, and candle reads only the zip format.

The legacy file is five pickles and the raw storages: magic number, protocol version, system
info, the state dict (tensors as persistent references to storages), the storage keys in file
order, then each storage as an int64 element count and its bytes. Tensors with no elements
beyond a scalar (BatchNorm's `num_batches_tracked`) are dropped.

    scripts/torch_legacy_to_safetensors.py IN.pth OUT.safetensors
"""

import collections
import json
import os
import pickle
import struct
import sys

import numpy as np

DTYPES = {"FloatStorage": (np.float32, "F32"), "LongStorage": (np.int64, "I64")}


class Storage:
    def __init__(self, kind, key):
        self.kind, self.key = kind, key


class TensorRef:
    def __init__(self, storage, offset, size, stride):
        self.storage, self.offset, self.size, self.stride = storage, offset, tuple(size), tuple(stride)


class Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return lambda storage, offset, size, stride, *_: TensorRef(storage, offset, size, stride)
        if module == "torch" and name in DTYPES:
            return name
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        raise pickle.UnpicklingError(f"unexpected global {module}.{name}")

    def persistent_load(self, pid):
        _, kind, key, _location, _numel, _view = pid
        return Storage(kind, key)


def load(path):
    """The state dict at `path` as {name: numpy array}."""
    with open(path, "rb") as f:
        for _ in range(3):  # magic number, protocol version, system info
            pickle.load(f)
        state = Unpickler(f).load()
        keys = pickle.load(f)
        kinds = {t.storage.key: t.storage.kind for t in state.values()}
        storages = {}
        for key in keys:
            (count,) = struct.unpack("<q", f.read(8))
            dtype = DTYPES[kinds[key]][0]
            storages[key] = np.frombuffer(f.read(count * np.dtype(dtype).itemsize), dtype=dtype)
    out = {}
    for name, t in state.items():
        flat = storages[t.storage.key]
        if not t.size:
            continue
        out[name] = np.lib.stride_tricks.as_strided(flat[t.offset:], t.size, [s * flat.itemsize for s in t.stride]).copy()
    return out


def save_safetensors(tensors, path):
    header, offset, blobs = {}, 0, []
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        kind = {np.dtype(np.float32): "F32", np.dtype(np.int64): "I64"}[a.dtype]
        header[name] = {"dtype": kind, "shape": list(a.shape), "data_offsets": [offset, offset + a.nbytes]}
        offset += a.nbytes
        blobs.append(a.tobytes())
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(text)) + text)
        for b in blobs:
            f.write(b)
    os.replace(tmp, path)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    tensors = load(sys.argv[1])
    save_safetensors(tensors, sys.argv[2])
    print(f"{len(tensors)} tensors -> {sys.argv[2]}")
