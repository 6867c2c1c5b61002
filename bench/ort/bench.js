'use strict';
// ONNX Runtime (CPU provider) timing of the CUT3R 512x384 ViT-L encoder, random weights.
// usage: node bench.js [--threads 2] [--warmup 2] [--runs 7] [--seed 0] [--model FILE]

const path = require('path');
const { performance } = require('perf_hooks');
const ort = require('onnxruntime-node');
const { buildEncoder, CFG } = require('./encoder_model');

function args() {
  const a = { threads: 2, warmup: 2, runs: 7, seed: 0, model: path.join(__dirname, 'cut3r-encoder-512x384.onnx') };
  const argv = process.argv.slice(2);
  for (let i = 0; i < argv.length; i += 2) {
    const k = argv[i].replace(/^--/, '');
    if (!(k in a) || argv[i + 1] === undefined) {
      console.error(`unknown or incomplete option ${argv[i]}`);
      process.exit(2);
    }
    a[k] = k === 'model' ? argv[i + 1] : Number(argv[i + 1]);
  }
  return a;
}

async function main() {
  const opt = args();
  console.log(`onnxruntime-node ${ort.env.versions.node} (common ${ort.env.versions.common}), node ${process.version}`);

  let t0 = performance.now();
  const m = buildEncoder(opt.model, opt.seed);
  const G = 1e9;
  console.log(`model: ${opt.model}, ${(m.bytes / 2 ** 20).toFixed(1)} MiB, ${(m.params / 1e6).toFixed(1)} M parameters, ` +
    `written in ${((performance.now() - t0) / 1000).toFixed(1)} s`);
  console.log(`MACs per image: ${(m.macs / G).toFixed(2)} G = patch embedding ${(m.patchMacs / G).toFixed(2)} G + ` +
    `${CFG.depth} blocks ${(m.blockMacs / G).toFixed(2)} G (analytic ${CFG.depth} x (12 N C^2 + 2 N^2 C), N = ${m.N}: ` +
    `${(m.analytic / G).toFixed(2)} G)`);
  if (m.blockMacs !== m.analytic) throw new Error('MAC count of the graph does not match the formula');

  t0 = performance.now();
  const runtime = await ort.InferenceSession.create(opt.model, {
    executionProviders: ['cpu'],
    intraOpNumThreads: opt.threads,
    interOpNumThreads: 1,
    executionMode: 'sequential',
    graphOptimizationLevel: 'all',
  });
  console.log(`model loaded in ${((performance.now() - t0) / 1000).toFixed(1)} s; ` +
    `intraOpNumThreads ${opt.threads}, interOpNumThreads 1, graph optimizations all`);

  const n = 3 * CFG.H * CFG.W;
  const img = new Float32Array(n);
  for (let i = 0; i < n; i++) img[i] = Math.sin(i * 0.001) * 0.8;
  const feeds = { image: new ort.Tensor('float32', img, [1, 3, CFG.H, CFG.W]) };

  let out;
  for (let i = 0; i < opt.warmup; i++) {
    t0 = performance.now();
    out = await runtime.run(feeds);
    console.log(`warm-up ${i + 1}: ${(performance.now() - t0).toFixed(1)} ms`);
  }
  const ms = [];
  const cpu0 = process.cpuUsage();
  for (let i = 0; i < opt.runs; i++) {
    t0 = performance.now();
    out = await runtime.run(feeds);
    ms.push(performance.now() - t0);
  }
  const cpu = process.cpuUsage(cpu0);
  const tok = out.tokens.data;
  let sum = 0;
  let finite = true;
  for (let i = 0; i < tok.length; i++) {
    sum += tok[i];
    if (!Number.isFinite(tok[i])) finite = false;
  }
  console.log(`output ${out.tokens.dims.join('x')}, mean ${(sum / tok.length).toExponential(3)}, ` +
    `${finite ? 'all finite' : 'NOT FINITE'}`);

  const sorted = [...ms].sort((a, b) => a - b);
  const mid = sorted.length >> 1;
  const median = sorted.length % 2 ? sorted[mid] : (sorted[mid - 1] + sorted[mid]) / 2;
  const mean = ms.reduce((a, b) => a + b, 0) / ms.length;
  const gflops = (t) => ((2 * m.macs) / (t * 1e6)).toFixed(1);
  console.log(`runs (ms): ${ms.map((t) => t.toFixed(1)).join(' ')}`);
  console.log(`encoder ms/image over ${ms.length} runs: min ${sorted[0].toFixed(1)}, median ${median.toFixed(1)}, ` +
    `mean ${mean.toFixed(1)}`);
  console.log(`GFLOP/s (2 x MACs / time): at min ${gflops(sorted[0])}, at median ${gflops(median)}, ` +
    `at mean ${gflops(mean)}`);
  // Below ~95% when other processes take the cores.
  const cpuPct = (100 * (cpu.user + cpu.system)) / 1000 / (ms.reduce((a, b) => a + b, 0) * opt.threads);
  console.log(`cpu: ${cpuPct.toFixed(0)}% (process CPU time / (wall time x ${opt.threads} threads) over the timed runs)`);
  await runtime.release();
}

main().catch((e) => {
  console.error(e);
  process.exit(1);
});
