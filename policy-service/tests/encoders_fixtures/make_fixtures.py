"""Writes the encoder test fixtures next to this script.

Run once with Pillow, sentencepiece and transformers==4.41.0 installed (no torch needed):
    python make_fixtures.py

* pillow_resize.safetensors: RGB inputs of odd sizes and Pillow 13's BICUBIC resize of each
  (and of RDT's expand2square of each), uint8.
* t5_spiece.model, t5_tokenizer.json + t5_tokenizer_cases.json: a small SentencePiece unigram model in T5's
  layout (pad 0, </s> 1, <unk> 2, 100 <extra_id_*>), converted by transformers' T5 converter
  exactly as AutoTokenizer converts google/t5-v1_1-xxl's spiece.model, with the ids the
  converted tokenizer gives for a few texts (padding="longest", truncation=True).
* instruction_dict.pt / instruction_view.pt: files in torch.save's zip layout (as written by
  torch 2.1: 64-byte aligned records, data descriptors, version 3), holding RDT's two
  instruction-embedding formats, bf16. Written without torch; the layout was checked against
  golden/rdt_tiny_runner_bf16.bin, a real torch.save file.
"""

import collections
import io
import json
import os
import pickle
import shutil
import struct
import sys
import types
import zlib

import numpy as np
from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))


def save_safetensors(path, tensors):
    header, blobs, offset = {}, [], 0
    for name, arr in tensors.items():
        arr = np.ascontiguousarray(arr)
        dtype = {np.uint8: "U8", np.float32: "F32"}[arr.dtype.type]
        data = arr.tobytes()
        header[name] = {"dtype": dtype, "shape": list(arr.shape), "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def expand2square(pil_img, background_color):  # RDT's, verbatim
    width, height = pil_img.size
    if width == height:
        return pil_img
    elif width > height:
        result = Image.new(pil_img.mode, (width, width), background_color)
        result.paste(pil_img, (0, (width - height) // 2))
        return result
    else:
        result = Image.new(pil_img.mode, (height, height), background_color)
        result.paste(pil_img, ((height - width) // 2, 0))
        return result


def resize_fixtures():
    rng = np.random.default_rng(7)
    # (input w, h, output w, h): both down, both up, 1x1, extreme aspect, width-only, height-only,
    # and both down with Pillow 13's vertical-first order (height shrinks > 2x the width's pixels).
    cases = [(37, 23, 16, 16), (23, 37, 56, 56), (1, 1, 5, 5), (500, 3, 56, 56), (7, 300, 64, 64),
             (40, 16, 16, 16), (16, 40, 16, 16), (64, 48, 96, 96), (30, 90, 28, 20)]
    out = {}
    for i, (w, h, ow, oh) in enumerate(cases):
        # Smooth gradients plus noise, so ringing and clipping at 0/255 both occur.
        yy, xx = np.mgrid[0:h, 0:w]
        base = np.stack([xx * 255 / max(w - 1, 1), yy * 255 / max(h - 1, 1), (xx + yy) % 256], -1)
        img = np.clip(base + rng.normal(0, 40, base.shape), 0, 255).astype(np.uint8)
        if i == 3:
            img[:, ::2] = 255  # hard edges
            img[:, 1::2] = 0
        pil = Image.fromarray(img)
        out[f"case{i}.input"] = img
        out[f"case{i}.resized"] = np.asarray(pil.resize((ow, oh), resample=Image.BICUBIC))
        out[f"case{i}.square_resized"] = np.asarray(expand2square(pil, (127, 127, 127)).resize((ow, oh), resample=Image.BICUBIC))
    save_safetensors(os.path.join(HERE, "pillow_resize.safetensors"), out)


def tokenizer_fixtures(tmp):
    import sentencepiece as spm
    from transformers import T5Tokenizer, T5TokenizerFast

    objects = ["cup", "bottle", "drawer", "towel", "sponge", "lid", "block", "bowl", "marker", "plate"]
    verbs = ["pick up", "put down", "open", "close", "wipe", "push", "pour water into", "move", "stack", "fold"]
    places = ["on the left", "on the right", "into the box", "next to the plate", "until one-third full"]
    lines = [f"{v} the {o} {p}" for v in verbs for o in objects for p in places]
    corpus = os.path.join(tmp, "corpus.txt")
    with open(corpus, "w") as f:
        f.write("\n".join(lines) + "\n")
    prefix = os.path.join(tmp, "spiece")
    spm.SentencePieceTrainer.train(
        input=corpus, model_prefix=prefix, vocab_size=120, model_type="unigram",
        pad_id=0, eos_id=1, unk_id=2, bos_id=-1, pad_piece="<pad>", eos_piece="</s>", unk_piece="<unk>",
        character_coverage=1.0, normalization_rule_name="nmt_nfkc", hard_vocab_limit=False,
    )
    slow = T5Tokenizer(vocab_file=prefix + ".model", extra_ids=100, legacy=True, model_max_length=1024)
    fast = T5TokenizerFast(vocab_file=prefix + ".model", extra_ids=100, legacy=True, from_slow=True,
                           model_max_length=1024)
    fast.backend_tokenizer.save(os.path.join(HERE, "t5_tokenizer.json"))
    shutil.copy(prefix + ".model", os.path.join(HERE, "t5_spiece.model"))
    texts = ["pour water into the cup until one-third full", "Open the Drawer!", "  wipe   the plate  ",
             "fold the towel ▁ next to the plate", "", "zebra éclair 42"]
    cases = []
    for t in texts:
        ids = fast(t, truncation=True)["input_ids"]
        cases.append({"text": t, "ids": ids, "slow_ids": slow(t, truncation=True)["input_ids"]})
    batch = fast(texts[:3], padding="longest", truncation=True)
    long_text = " ".join(["stack the block"] * 40)
    trunc = fast(long_text, truncation=True, max_length=16)["input_ids"]
    with open(os.path.join(HERE, "t5_tokenizer_cases.json"), "w") as f:
        json.dump({"cases": cases, "batch_texts": texts[:3], "batch_ids": batch["input_ids"],
                   "batch_mask": batch["attention_mask"], "truncate_text": long_text, "truncate_max": 16,
                   "truncate_ids": trunc, "vocab_size": len(fast)}, f, ensure_ascii=False, indent=1)


# ---- torch.save without torch -------------------------------------------------------------

def _fake_torch():
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")

    class BFloat16Storage:
        pass

    BFloat16Storage.__module__ = "torch"
    BFloat16Storage.__qualname__ = "BFloat16Storage"

    def _rebuild_tensor_v2(*args):
        raise RuntimeError("fixture writer only")

    _rebuild_tensor_v2.__module__ = "torch._utils"
    _rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
    torch.BFloat16Storage = BFloat16Storage
    utils._rebuild_tensor_v2 = _rebuild_tensor_v2
    torch._utils = utils
    sys.modules["torch"] = torch
    sys.modules["torch._utils"] = utils
    return BFloat16Storage, _rebuild_tensor_v2


class FakeTensor:
    """Pickles like a CPU torch tensor: _rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict())."""

    def __init__(self, key, storage_numel, offset, shape, rebuild, storage_cls):
        self.key, self.numel, self.offset, self.shape = key, storage_numel, offset, shape
        self.rebuild, self.storage_cls = rebuild, storage_cls

    def __reduce__(self):
        stride, acc = [], 1
        for d in reversed(self.shape):
            stride.insert(0, acc)
            acc *= d
        storage = StorageRef(("storage", self.storage_cls, self.key, "cpu", self.numel))
        return (self.rebuild, (storage, self.offset, tuple(self.shape), tuple(stride), False, collections.OrderedDict()))


class StorageRef:
    def __init__(self, pid):
        self.pid = pid


class TorchPickler(pickle.Pickler):
    def persistent_id(self, obj):
        return obj.pid if isinstance(obj, StorageRef) else None


def bf16_bytes(values):
    f = np.asarray(values, dtype=np.float32).view(np.uint32)
    rounded = ((f + 0x7FFF + ((f >> 16) & 1)) >> 16).astype(np.uint16)  # round to nearest even
    return rounded.astype("<u2").tobytes()


def write_torch_zip(path, root, records):
    """torch 2.1's PyTorchStreamWriter layout: stored, flag 0x0808 + data descriptor, every record's
    data 64-byte aligned by an 'FB' extra field padded with 'Z'."""
    out = io.BytesIO()
    central = []
    for name, data in records:
        name = f"{root}/{name}".encode()
        offset = out.tell()
        base = offset + 30 + len(name)
        pad = (-(base + 4)) % 64
        extra = b"FB" + struct.pack("<H", pad) + b"Z" * pad
        crc = zlib.crc32(data)
        out.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, 0, 0x0808, 0, 0, 0x2100, 0, 0, 0, len(name), len(extra)))
        out.write(name + extra)
        assert out.tell() % 64 == 0
        out.write(data)
        out.write(struct.pack("<IIII", 0x08074B50, crc, len(data), len(data)))
        central.append((name, crc, len(data), offset))
    cd_start = out.tell()
    for name, crc, size, offset in central:
        out.write(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 0, 0, 0x0808, 0, 0, 0x2100, crc, size, size,
                              len(name), 0, 0, 0, 0, 0, offset))
        out.write(name)
    cd_size = out.tell() - cd_start
    out.write(struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(central), len(central), cd_size, cd_start, 0))
    with open(path, "wb") as f:
        f.write(out.getvalue())


def torch_save(path, obj, storages):
    buf = io.BytesIO()
    TorchPickler(buf, protocol=2).dump(obj)
    root = os.path.splitext(os.path.basename(path))[0]
    records = [("data.pkl", buf.getvalue()), ("byteorder", b"little")]
    records += [(f"data/{k}", v) for k, v in storages]
    records += [("version", b"3\n"), (".data/serialization_id", b"1234567890123456789012345678901234567890")]
    write_torch_zip(path, root, records)


def embedding_values(n):
    # Exactly representable in bf16: multiples of 1/8 in [-2, 2].
    return [((i * 7) % 33 - 16) / 8.0 for i in range(n)]


def pt_fixtures():
    storage_cls, rebuild = _fake_torch()
    # encode_lang.py: {"name", "instruction", "embeddings": (1, L, D)}.
    l, d = 5, 8
    t = FakeTensor("0", l * d, 0, [1, l, d], rebuild, storage_cls)
    obj = {"name": "pour_water", "instruction": "pour water into the cup", "embeddings": t}
    torch_save(os.path.join(HERE, "instruction_dict.pt"), obj, [("0", bf16_bytes(embedding_values(l * d)))])
    # encode_lang_batch.py: a bare (L, D) tensor that is a view into a larger storage (offset 1 row).
    rows = 4
    t = FakeTensor("0", rows * d, d, [3, d], rebuild, storage_cls)
    torch_save(os.path.join(HERE, "instruction_view.pt"), t, [("0", bf16_bytes(embedding_values(rows * d)))])


if __name__ == "__main__":
    import tempfile

    resize_fixtures()
    with tempfile.TemporaryDirectory() as tmp:
        tokenizer_fixtures(tmp)
    pt_fixtures()
