'use strict';
// Writes the CUT3R ViT-L encoder (512x384 input) as an ONNX model with seeded random weights.
// The protobuf is encoded by hand: only the few ONNX messages a graph of plain ops needs.

const fs = require('fs');

// ---- protobuf wire format ----
// A message is a list of Buffers ("chunks") so that the 1.2 GB of weights are never copied
// into one buffer; nested messages are written as tag, length, chunks.

function varint(n) {
  // n: integer Number or BigInt; negative values as 64-bit two's complement (10 bytes)
  let v = BigInt(n);
  if (v < 0n) v += 1n << 64n;
  const out = [];
  while (v >= 0x80n) {
    out.push(Number(v & 0x7fn) | 0x80);
    v >>= 7n;
  }
  out.push(Number(v));
  return Buffer.from(out);
}

class Msg {
  constructor() {
    this.chunks = [];
    this.length = 0;
  }
  push(buf) {
    this.chunks.push(buf);
    this.length += buf.length;
    return this;
  }
  key(field, wire) {
    return this.push(varint(field * 8 + wire));
  }
  int(field, n) {
    return this.key(field, 0).push(varint(n));
  }
  float(field, x) {
    const b = Buffer.alloc(4);
    b.writeFloatLE(x);
    return this.key(field, 5).push(b);
  }
  bytes(field, buf) {
    return this.key(field, 2).push(varint(buf.length)).push(buf);
  }
  str(field, s) {
    return this.bytes(field, Buffer.from(s, 'utf8'));
  }
  msg(field, m) {
    this.key(field, 2).push(varint(m.length));
    for (const c of m.chunks) this.push(c);
    return this;
  }
}

// ---- ONNX messages (field numbers from onnx.proto) ----
const FLOAT = 1;
const INT64 = 7;

function tensorProto(name, dims, dataType, raw) {
  const t = new Msg();
  for (const d of dims) t.int(1, d); // dims
  t.int(2, dataType); // data_type
  t.str(8, name); // name
  t.bytes(9, raw); // raw_data
  return t;
}

function attribute(name, value) {
  const a = new Msg().str(1, name);
  if (Array.isArray(value)) {
    for (const v of value) a.int(8, v); // ints
    a.int(20, 7); // AttributeType INTS
  } else if (Number.isInteger(value)) {
    a.int(3, value).int(20, 2); // i, INT
  } else {
    a.float(2, value).int(20, 1); // f, FLOAT
  }
  return a;
}

function nodeProto(op, inputs, outputs, attrs, name) {
  const n = new Msg();
  for (const i of inputs) n.str(1, i);
  for (const o of outputs) n.str(2, o);
  n.str(3, name);
  n.str(4, op);
  for (const [k, v] of Object.entries(attrs || {})) n.msg(5, attribute(k, v));
  return n;
}

function valueInfo(name, dims) {
  const shape = new Msg();
  for (const d of dims) shape.msg(1, new Msg().int(1, d)); // dim { dim_value }
  const tensorType = new Msg().int(1, FLOAT).msg(2, shape); // elem_type, shape
  const type = new Msg().msg(1, tensorType); // tensor_type
  return new Msg().str(1, name).msg(2, type);
}

// ---- seeded random weights ----
function rng(seed) {
  // xorshift32
  let s = seed >>> 0 || 1;
  return () => {
    s ^= s << 13;
    s >>>= 0;
    s ^= s >>> 17;
    s ^= s << 5;
    s >>>= 0;
    return s / 4294967296; // [0, 1)
  };
}

// ---- graph builder ----
class Graph {
  constructor(seed) {
    this.nodes = [];
    this.inits = [];
    this.count = 0;
    this.macs = 0; // multiply-adds of Conv / Gemm / MatMul, counted from the shapes
    this.params = 0;
    this.rand = rng(seed);
  }
  tmp(prefix) {
    return `${prefix}_${this.count++}`;
  }
  op(type, inputs, attrs, nOut = 1) {
    const outs = [];
    for (let i = 0; i < nOut; i++) outs.push(this.tmp(type));
    this.nodes.push(nodeProto(type, inputs, outs, attrs, this.tmp(type + 'Node')));
    return nOut === 1 ? outs[0] : outs;
  }
  floatInit(name, dims, data) {
    this.inits.push(tensorProto(name, dims, FLOAT, Buffer.from(data.buffer, data.byteOffset, data.byteLength)));
    return name;
  }
  intInit(values) {
    const name = this.tmp('const_i64');
    const data = BigInt64Array.from(values.map(BigInt));
    this.inits.push(tensorProto(name, [values.length], INT64, Buffer.from(data.buffer)));
    return name;
  }
  scalar(x) {
    return this.floatInit(this.tmp('const_f32'), [], Float32Array.of(x));
  }
  // Uniform in [center - scale, center + scale].
  param(name, dims, scale, center = 0) {
    const n = dims.reduce((a, b) => a * b, 1);
    const data = new Float32Array(n);
    for (let i = 0; i < n; i++) data[i] = center + scale * (2 * this.rand() - 1);
    this.params += n;
    return this.floatInit(name, dims, data);
  }

  // y[M, N] = x[M, K] W^T + b, W stored [N, K] as in PyTorch.
  linear(x, name, M, K, N) {
    const w = this.param(name + '.weight', [N, K], 1 / Math.sqrt(K));
    const b = this.param(name + '.bias', [N], 0.02);
    this.macs += M * K * N;
    return this.op('Gemm', [x, w, b], { transB: 1 });
  }
  layerNorm(x, name, C) {
    const g = this.param(name + '.weight', [C], 0.1, 1);
    const b = this.param(name + '.bias', [C], 0.02);
    return this.op('LayerNormalization', [x, g, b], { axis: -1, epsilon: 1e-6 });
  }
  matmul(a, b, macs) {
    this.macs += macs;
    return this.op('MatMul', [a, b]);
  }

  writeModel(path, input, inputDims, output, outputDims) {
    const graph = new Msg();
    for (const n of this.nodes) graph.msg(1, n);
    graph.str(2, 'cut3r_encoder');
    for (const t of this.inits) graph.msg(5, t);
    graph.msg(11, valueInfo(input, inputDims));
    graph.msg(12, valueInfo(output, outputDims));

    const model = new Msg();
    model.int(1, 8); // ir_version 8 (opset 17)
    model.msg(8, new Msg().str(1, '').int(2, 17)); // opset_import: default domain, 17
    model.str(2, 'mut3r bench/ort');
    model.msg(7, graph);

    const fd = fs.openSync(path + '.part', 'w');
    for (const c of model.chunks) fs.writeSync(fd, c);
    fs.closeSync(fd);
    fs.renameSync(path + '.part', path);
    return model.length;
  }
}

// CUT3R encoder config (ViT-L/16 at 512x384).
const CFG = { H: 384, W: 512, patch: 16, dim: 1024, depth: 24, heads: 16, mlp: 4096, ropeBase: 100 };

// cos / sin tables [N, 64] for "t * COS + swap(t) * SIN", where swap exchanges the 16-channel
// quarters (0,1)(2,3): channels 0..31 turn with the row y, 32..63 with the column x, and the
// pair (j, j+16) of each half by the angle pos * base^(-j/16).
function ropeTables(gh, gw, base) {
  const N = gh * gw;
  const cos = new Float32Array(N * 64);
  const sin = new Float32Array(N * 64);
  for (let y = 0; y < gh; y++) {
    for (let x = 0; x < gw; x++) {
      const t = y * gw + x;
      for (let half = 0; half < 2; half++) {
        const pos = half === 0 ? y : x;
        for (let j = 0; j < 16; j++) {
          const a = pos * Math.pow(base, -j / 16);
          const o = t * 64 + half * 32 + j;
          cos[o] = cos[o + 16] = Math.cos(a);
          sin[o] = -Math.sin(a); // out_a = a cos - b sin
          sin[o + 16] = Math.sin(a); // out_b = b cos + a sin
        }
      }
    }
  }
  return { cos, sin };
}

function buildEncoder(path, seed = 0) {
  const { H, W, patch, dim: C, depth, heads, mlp } = CFG;
  const gh = H / patch;
  const gw = W / patch;
  const N = gh * gw;
  const hd = C / heads;
  const g = new Graph(seed);

  // Patch embedding: Conv 3 -> C, kernel = stride = 16, then tokens [N, C] in row-major order.
  const pw = g.param('patch_embed.weight', [C, 3, patch, patch], 1 / Math.sqrt(3 * patch * patch));
  const pb = g.param('patch_embed.bias', [C], 0.02);
  g.macs += N * C * 3 * patch * patch;
  const patchMacs = g.macs;
  let x = g.op('Conv', ['image', pw, pb], { kernel_shape: [patch, patch], strides: [patch, patch] });
  x = g.op('Reshape', [x, g.intInit([C, N])]);
  x = g.op('Transpose', [x], { perm: [1, 0] });

  const rope = ropeTables(gh, gw, CFG.ropeBase);
  const ropeCos = g.floatInit('rope.cos', [N, hd], rope.cos);
  const ropeSin = g.floatInit('rope.sin', [N, hd], rope.sin);
  const applyRope = (t) => {
    // t: [1, heads, N, 64]
    const q = g.op('Split', [t, g.intInit([16, 16, 16, 16])], { axis: 3 }, 4);
    const swapped = g.op('Concat', [q[1], q[0], q[3], q[2]], { axis: 3 });
    return g.op('Add', [g.op('Mul', [t, ropeCos]), g.op('Mul', [swapped, ropeSin])]);
  };
  const scale = g.scalar(1 / Math.sqrt(hd));
  const qkvShape = g.intInit([N, 3, heads, hd]);
  const tokShape = g.intInit([N, C]);
  const split3 = g.intInit([1, 1, 1]);

  for (let i = 0; i < depth; i++) {
    const p = `enc_blocks.${i}`;
    // x += proj(attn(LN(x)))
    let h = g.layerNorm(x, `${p}.norm1`, C);
    h = g.linear(h, `${p}.attn.qkv`, N, C, 3 * C);
    h = g.op('Reshape', [h, qkvShape]);
    h = g.op('Transpose', [h], { perm: [1, 2, 0, 3] }); // [3, heads, N, hd]
    let [q, k, v] = g.op('Split', [h, split3], { axis: 0 }, 3); // each [1, heads, N, hd]
    q = g.op('Mul', [applyRope(q), scale]);
    k = applyRope(k);
    const kt = g.op('Transpose', [k], { perm: [0, 1, 3, 2] });
    let a = g.matmul(q, kt, heads * N * N * hd);
    a = g.op('Softmax', [a], { axis: -1 });
    a = g.matmul(a, v, heads * N * N * hd);
    a = g.op('Transpose', [a], { perm: [0, 2, 1, 3] }); // [1, N, heads, hd]
    a = g.op('Reshape', [a, tokShape]);
    a = g.linear(a, `${p}.attn.proj`, N, C, C);
    x = g.op('Add', [x, a]);
    // x += fc2(GELU(fc1(LN(x)))), GELU(u) = u (1 + erf(u / sqrt 2)) 0.5 as PyTorch exports it
    h = g.layerNorm(x, `${p}.norm2`, C);
    h = g.linear(h, `${p}.mlp.fc1`, N, C, mlp);
    const e = g.op('Erf', [g.op('Div', [h, g.scalar(Math.SQRT2)])]);
    h = g.op('Mul', [g.op('Mul', [h, g.op('Add', [e, g.scalar(1)])]), g.scalar(0.5)]);
    h = g.linear(h, `${p}.mlp.fc2`, N, mlp, C);
    x = g.op('Add', [x, h]);
  }
  x = g.layerNorm(x, 'enc_norm', C);
  x = g.op('Reshape', [x, g.intInit([1, N, C])]);
  g.nodes.push(nodeProto('Identity', [x], ['tokens'], {}, 'output'));

  const bytes = g.writeModel(path, 'image', [1, 3, H, W], 'tokens', [1, N, C]);
  // Analytic count, as bench/frame_macs.cpp has it: depth * (12 N C^2 + 2 N^2 C) + patch embedding.
  const analytic = depth * (12 * N * C * C + 2 * N * N * C);
  return { bytes, params: g.params, macs: g.macs, patchMacs, blockMacs: g.macs - patchMacs, analytic, N, CFG };
}

module.exports = { buildEncoder, CFG };
