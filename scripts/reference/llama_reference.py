#!/usr/bin/env python3
"""Independent float64 numpy reference for the LLaMA decoder (shares no code with the Rust side).

  python3 scripts/reference/llama_reference.py tiny
      writes tests/fixtures/tiny_llama/: a random-weight LLaMA in the Hugging Face layout
      (config.json, model.safetensors in f16, tokenizer.json), a PEFT LoRA adapter
      (lora/adapter_config.json, lora/adapter_model.safetensors) and expected.json: every logit
      of fixed token sequences, plain, with the adapter, and with prefix embeddings.
  python3 scripts/reference/llama_reference.py smollm2 [GGUF]
      writes tests/fixtures/gguf_smollm2.json: dequantized values of the first blocks of real
      SmolLM2 tensors of every quantized type (by the `gguf` package's own dequantizer), and
      greedy continuations of fixed prompts by an f64 forward pass on the dequantized weights,
      with the prompt tokenized by the byte-level BPE below (GGUF merges, GPT-2 regex with
      single digits, as llama.cpp's "smollm" pre-tokenizer).

Made with numpy 2.4.6, gguf 0.17.1 (pip install gguf), Python 3.11.
"""
import json
import struct
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]

# ---------------------------------------------------------------- forward pass (float64)


def rms_norm(x, w, eps):
    return x / np.sqrt(np.mean(x * x, axis=-1, keepdims=True) + eps) * w


def rope(x, pos, theta, interleaved):
    """x [T, H, D]; pairs (2i, 2i+1) when interleaved (GGUF), else (i, i + D/2) (HF)."""
    d = x.shape[-1]
    inv = theta ** (-np.arange(0, d, 2, dtype=np.float64) / d)
    ang = pos[:, None].astype(np.float64) * inv[None, :]  # [T, D/2]
    c, s = np.cos(ang)[:, None, :], np.sin(ang)[:, None, :]
    out = x.copy()
    if interleaved:
        a, b = x[..., 0::2], x[..., 1::2]
        out[..., 0::2] = a * c - b * s
        out[..., 1::2] = a * s + b * c
    else:
        a, b = x[..., : d // 2], x[..., d // 2 :]
        out[..., : d // 2] = a * c - b * s
        out[..., d // 2 :] = a * s + b * c
    return out


def forward(W, cfg, emb, lora=None):
    """emb [T, hidden] input embeddings of a whole sequence from position 0; logits [T, vocab].
    W: dict of float64 arrays, Linear weights [out, in]. lora: {(layer, module): (A, B, scale)}
    or (A, B, scale, dropout factors of the adapter's input)."""
    T = emb.shape[0]
    H, KV, D = cfg["heads"], cfg["kv_heads"], cfg["head_dim"]
    pos = np.arange(T)
    x = emb.astype(np.float64)

    def lin(h, l, m):
        y = h @ W[(l, m)].T
        if lora and (l, m) in lora:
            A, B, s = lora[(l, m)][:3]
            # An optional 4th element: the adapter's dropout factors [T, in] (0 or 1/(1-p)).
            hd = h * lora[(l, m)][3] if len(lora[(l, m)]) > 3 else h
            y = y + s * (hd @ A.T) @ B.T
        return y

    for l in range(cfg["layers"]):
        h = rms_norm(x, W[(l, "input_layernorm")], cfg["eps"])
        q = lin(h, l, "q_proj").reshape(T, H, D)
        k = lin(h, l, "k_proj").reshape(T, KV, D)
        v = lin(h, l, "v_proj").reshape(T, KV, D)
        q = rope(q, pos, cfg["theta"], cfg["interleaved"])
        k = rope(k, pos, cfg["theta"], cfg["interleaved"])
        att = np.zeros((T, H, D))
        mask = np.triu(np.full((T, T), -np.inf), 1)
        for hh in range(H):
            kh = hh // (H // KV)
            sc = q[:, hh, :] @ k[:, kh, :].T / np.sqrt(D) + mask
            sc = np.exp(sc - sc.max(axis=1, keepdims=True))
            sc /= sc.sum(axis=1, keepdims=True)
            att[:, hh, :] = sc @ v[:, kh, :]
        x = x + lin(att.reshape(T, H * D), l, "o_proj")
        h = rms_norm(x, W[(l, "post_attention_layernorm")], cfg["eps"])
        g = lin(h, l, "gate_proj")
        u = lin(h, l, "up_proj")
        x = x + lin(g / (1 + np.exp(-g)) * u, l, "down_proj")
    x = rms_norm(x, W["norm"], cfg["eps"])
    return x @ W["lm_head"].T


# ---------------------------------------------------------------- tiny HF fixture


def write_safetensors(path, tensors, dtype):
    header, blobs, off = {}, [], 0
    for name, arr in tensors.items():
        raw = np.ascontiguousarray(arr.astype(dtype)).tobytes()
        header[name] = {"dtype": "F16" if dtype == np.float16 else "F32",
                        "shape": list(arr.shape), "data_offsets": [off, off + len(raw)]}
        blobs.append(raw)
        off += len(raw)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def bytes_to_unicode():
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, map(chr, cs)))


def tiny():
    out = ROOT / "tests/fixtures/tiny_llama"
    (out / "lora").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(20240531)
    cfg = dict(layers=2, hidden=64, inter=128, heads=4, kv_heads=2, head_dim=16, vocab=256,
               eps=1e-5, theta=10000.0, interleaved=False)
    hid, inter = cfg["hidden"], cfg["inter"]
    shapes = {"q_proj": (64, 64), "k_proj": (32, 64), "v_proj": (32, 64), "o_proj": (64, 64),
              "gate_proj": (inter, hid), "up_proj": (inter, hid), "down_proj": (hid, inter)}
    st, W = {}, {}

    def put(name, key, arr):
        arr16 = arr.astype(np.float16)
        st[name] = arr16
        W[key] = arr16.astype(np.float64)

    put("model.embed_tokens.weight", "embed", rng.normal(0, 1.0, (256, hid)))
    for l in range(cfg["layers"]):
        for m, (o, i) in shapes.items():
            part = "mlp" if m in ("gate_proj", "up_proj", "down_proj") else "self_attn"
            put(f"model.layers.{l}.{part}.{m}.weight", (l, m), rng.normal(0, 1 / np.sqrt(i), (o, i)))
        put(f"model.layers.{l}.input_layernorm.weight", (l, "input_layernorm"), 1 + 0.1 * rng.normal(size=hid))
        put(f"model.layers.{l}.post_attention_layernorm.weight", (l, "post_attention_layernorm"), 1 + 0.1 * rng.normal(size=hid))
    put("model.norm.weight", "norm", 1 + 0.1 * rng.normal(size=hid))
    put("lm_head.weight", "lm_head", rng.normal(0, 1 / np.sqrt(hid), (256, hid)))
    write_safetensors(out / "model.safetensors", st, np.float16)
    (out / "config.json").write_text(json.dumps({
        "architectures": ["LlamaForCausalLM"], "model_type": "llama", "vocab_size": 256,
        "hidden_size": hid, "intermediate_size": inter, "num_hidden_layers": cfg["layers"],
        "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 16, "rms_norm_eps": 1e-5,
        "rope_theta": 10000.0, "max_position_embeddings": 2048, "tie_word_embeddings": False,
        "bos_token_id": 1, "eos_token_id": 2, "torch_dtype": "float16"}, indent=1))
    # Byte-level tokenizer: the 256 byte symbols, no merges.
    b2u = bytes_to_unicode()
    (out / "tokenizer.json").write_text(json.dumps({
        "version": "1.0", "truncation": None, "padding": None, "added_tokens": [],
        "normalizer": None,
        "pre_tokenizer": {"type": "ByteLevel", "add_prefix_space": False, "trim_offsets": True, "use_regex": True},
        "post_processor": None,
        "decoder": {"type": "ByteLevel", "add_prefix_space": False, "trim_offsets": True, "use_regex": True},
        "model": {"type": "BPE", "dropout": None, "unk_token": None, "continuing_subword_prefix": None,
                  "end_of_word_suffix": None, "fuse_unk": False, "byte_fallback": False,
                  "vocab": {b2u[b]: b for b in range(256)}, "merges": []}}))
    # LoRA adapter (PEFT layout), r = 4, alpha = 8.
    r, alpha = 4, 8.0
    targets = ["q_proj", "v_proj", "o_proj", "gate_proj", "down_proj"]
    lst, lora = {}, {}
    for l in range(cfg["layers"]):
        for m in targets:
            o, i = shapes[m]
            part = "mlp" if m in ("gate_proj", "up_proj", "down_proj") else "self_attn"
            A = rng.normal(0, 0.3, (r, i)).astype(np.float32)
            B = rng.normal(0, 0.3, (o, r)).astype(np.float32)
            base = f"base_model.model.model.layers.{l}.{part}.{m}"
            lst[base + ".lora_A.weight"], lst[base + ".lora_B.weight"] = A, B
            lora[(l, m)] = (A.astype(np.float64), B.astype(np.float64), alpha / r)
    write_safetensors(out / "lora/adapter_model.safetensors", lst, np.float32)
    (out / "lora/adapter_config.json").write_text(json.dumps({
        "peft_type": "LORA", "r": r, "lora_alpha": alpha, "target_modules": targets,
        "lora_dropout": 0.0, "bias": "none", "task_type": "CAUSAL_LM"}, indent=1))
    seqs = {"a": [int(t) for t in rng.integers(0, 256, 13)], "b": [int(t) for t in rng.integers(0, 256, 6)]}
    exp = {"made_by": "python3 scripts/reference/llama_reference.py tiny (numpy %s, float64)" % np.__version__}
    for name, toks in seqs.items():
        emb = W["embed"][toks]
        exp["tokens_" + name] = toks
        exp["logits_" + name] = forward(W, cfg, emb).ravel().tolist()
        exp["lora_logits_" + name] = forward(W, cfg, emb, lora).ravel().tolist()
    # Prefix embeddings: rows 2..5 of sequence a replaced.
    pre = rng.normal(0, 1.0, (3, hid)).astype(np.float32)
    emb = W["embed"][seqs["a"]].copy()
    emb[2:5] = pre
    exp["prefix_at"] = 2
    exp["prefix_embeddings"] = pre.ravel().tolist()
    exp["prefix_logits_a"] = forward(W, cfg, emb).ravel().tolist()
    (out / "expected.json").write_text(json.dumps(exp))
    print("wrote", out)


# ---------------------------------------------------------------- SmolLM2 (GGUF)


def bpe_tokenize(text, tokens, merges, specials):
    import regex
    vocab = {t: i for i, t in enumerate(tokens)}
    ranks = {tuple(m.split(" ")): i for i, m in enumerate(merges)}
    b2u = bytes_to_unicode()
    pat = regex.compile(r"""'s|'t|'re|'ve|'m|'ll|'d| ?\p{L}+| ?\p{N}+| ?[^\s\p{L}\p{N}]+|\s+(?!\S)|\s+""")
    ids = []
    parts = regex.split("(" + "|".join(regex.escape(s) for s in specials) + ")", text) if specials else [text]
    for part in parts:
        if part in specials:
            ids.append(vocab[part])
            continue
        for digit_split in regex.split(r"(\p{N})", part):
            if not digit_split:
                continue
            for word in pat.findall(digit_split):
                sym = [b2u[b] for b in word.encode("utf-8")]
                while len(sym) > 1:
                    pairs = [(ranks.get((sym[i], sym[i + 1]), 1 << 60), i) for i in range(len(sym) - 1)]
                    best, i = min(pairs)
                    if best == 1 << 60:
                        break
                    sym = sym[:i] + [sym[i] + sym[i + 1]] + sym[i + 2:]
                ids.extend(vocab[s] for s in sym)
    return ids


PROMPTS = [
    ("plain", "The capital of France is"),
    ("chat", "<|im_start|>system\nYou are a helpful AI assistant named SmolLM, trained by Hugging Face<|im_end|>\n"
             "<|im_start|>user\nWhich way should I turn at the next intersection to reach the park?<|im_end|>\n"
             "<|im_start|>assistant\n"),
    ("digits", "Count: 1, 2, 3, 4,"),
]
N_NEW = 8


def load_smollm2(path):
    """Dequantized float64 weights of a GGUF LLaMA in its own (interleaved RoPE) layout, the
    config, the GGUF tokenizer's tokens, merges and special tokens, and the reader and the
    dequantizer (for the fixture of raw blocks)."""
    import gguf
    from gguf import quants
    rd = gguf.GGUFReader(path)
    f = {k: v for k, v in rd.fields.items()}

    def meta(k):
        return f[k].contents()

    tensors = {t.name: t for t in rd.tensors}

    def deq(name):
        t = tensors[name]
        a = quants.dequantize(t.data, t.tensor_type)
        return np.asarray(a, dtype=np.float64).reshape(list(reversed([int(d) for d in t.shape])))

    cfg = dict(layers=int(meta("llama.block_count")), heads=int(meta("llama.attention.head_count")),
               kv_heads=int(meta("llama.attention.head_count_kv")),
               head_dim=int(meta("llama.embedding_length")) // int(meta("llama.attention.head_count")),
               eps=float(meta("llama.attention.layer_norm_rms_epsilon")),
               theta=float(meta("llama.rope.freq_base")), interleaved=True)
    names = {"q_proj": "attn_q", "k_proj": "attn_k", "v_proj": "attn_v", "o_proj": "attn_output",
             "gate_proj": "ffn_gate", "up_proj": "ffn_up", "down_proj": "ffn_down",
             "input_layernorm": "attn_norm", "post_attention_layernorm": "ffn_norm"}
    W = {}
    for l in range(cfg["layers"]):
        for m, g in names.items():
            W[(l, m)] = deq(f"blk.{l}.{g}.weight")
    W["norm"] = deq("output_norm.weight")
    W["embed"] = deq("token_embd.weight")
    W["lm_head"] = W["embed"] if "output.weight" not in tensors else deq("output.weight")
    toks = [bytes(t).decode("utf-8") if not isinstance(t, str) else t for t in meta("tokenizer.ggml.tokens")]
    merges = meta("tokenizer.ggml.merges")
    types = meta("tokenizer.ggml.token_type")
    specials = sorted([t for t, ty in zip(toks, types) if ty in (3, 4)], key=len, reverse=True)
    return W, cfg, (toks, merges, specials), rd, deq


def smollm2(path):
    import gguf
    W, cfg, (toks, merges, specials), rd, deq = load_smollm2(path)
    fx = {"made_by": "python3 scripts/reference/llama_reference.py smollm2 (numpy %s, gguf %s)"
          % (np.__version__, getattr(gguf, "__version__", "0.17.1")), "blocks": []}
    # Dequantization fixture: the first 4 blocks (128 values) of row 0 and of the last row.
    seen = set()
    for t in rd.tensors:
        ty = t.tensor_type.name
        if ty in ("F32",) or (ty in seen and len([b for b in fx["blocks"] if b["type"] == ty]) >= 2):
            continue
        seen.add(ty)
        full = deq(t.name)
        rows = full.reshape(-1, full.shape[-1])
        fx["blocks"].append({"tensor": t.name, "type": ty, "shape": list(full.shape),
                             "row0": rows[0, :128].tolist(), "last_row": rows[-1, :128].tolist()})
    fx["greedy"] = []
    for name, text in PROMPTS:
        ids = bpe_tokenize(text, toks, merges, specials)
        seq = list(ids)
        first_logits = None
        for step in range(N_NEW):
            logits = forward(W, cfg, W["embed"][seq])[-1]
            if step == 0:
                first_logits = logits
            srt = np.sort(logits)
            seq.append(int(np.argmax(logits)))
            print(name, step, seq[-1], "margin", srt[-1] - srt[-2], file=sys.stderr)
        fx["greedy"].append({"name": name, "prompt": text, "prompt_ids": ids, "continuation": seq[len(ids):],
                             "first_logits_top": [[int(i), float(first_logits[i])] for i in np.argsort(-first_logits)[:20]]})
    (ROOT / "tests/fixtures/gguf_smollm2.json").write_text(json.dumps(fx))
    print("wrote tests/fixtures/gguf_smollm2.json")


if __name__ == "__main__":
    if sys.argv[1] == "tiny":
        tiny()
    elif sys.argv[1] == "smollm2":
        smollm2(sys.argv[2] if len(sys.argv) > 2 else str(ROOT / "weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf"))
