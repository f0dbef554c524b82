"""Timing of bench/bench.py: warm-up and timed calls, percentiles, peak memory, and the rows
of the inference, training-step and pretrained (``--inputs real``) tables."""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import threading
import time
from typing import Any, Callable

import numpy as np
import psutil
import torch

from dg_plugin.batching import collate_pairs

from bench_inputs import (REAL_PAIRS, STREET_FRAMES, make_pair, make_real_pair, real_features,
                          real_image_set, to_device)
from bench_matchers import (TRAIN_MATCHERS, VARIANTS, build_matcher, build_real_matchers,
                            input_dim, lightglue_diagnostics, skipped)


# glibc: keep freed memory in the heap instead of returning it to the OS after every large free.
# 32 MiB is the largest mmap threshold glibc accepts on 64-bit (larger values are ignored).
TUNED_ALLOCATOR_ENV = {"MALLOC_MMAP_THRESHOLD_": str(32 * 1024 * 1024),
                       "MALLOC_TRIM_THRESHOLD_": str(8 * 1024 ** 3)}


def tuned_env_active() -> bool:
    return all(os.environ.get(key) == value for key, value in TUNED_ALLOCATOR_ENV.items())


# Measurement --------------------------------------------------------------------------------

def _synchronize(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _release_free_memory() -> None:
    """Give glibc's cached free memory back to the OS, so the next call's growth shows in RSS."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def peak_memory_mb(call: Callable[[], Any], device: str) -> float:
    """Peak memory of one call above the memory before it (module docstring)."""
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
        call()
        torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - before) / 2 ** 20
    process = psutil.Process()
    _release_free_memory()
    before = process.memory_info().rss
    peak = [before]
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], process.memory_info().rss)
            time.sleep(0.001)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        call()
    finally:
        done.set()
        sampler.join()
    return (max(peak[0], process.memory_info().rss) - before) / 2 ** 20


def summarize(times_s: list[float]) -> dict[str, float]:
    values = np.asarray(times_s) * 1e3
    return {"median_ms": float(np.median(values)), "p10_ms": float(np.percentile(values, 10)),
            "p90_ms": float(np.percentile(values, 90))}


def _autocast(device: str, precision: str):
    if precision == "bf16":
        return torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16)
    return contextlib.nullcontext()


def bench_inference(args: argparse.Namespace, device: str, precision: str,
                    allocator: str) -> list[dict[str, Any]]:
    """Median / p10 / p90 / peak memory of every (matcher, variant) at every size."""
    entries = [(model, variant) for model in args.matchers for variant in VARIANTS[model]
               if not skipped(args, model, variant)]
    built = {}
    for model, variant in entries:
        matcher, run = build_matcher(model, variant, input_dim(args))
        built[model, variant] = (matcher.to(device).eval(), run)
    rows = []
    for n in args.sizes:
        pair = to_device(make_pair(n, 0, args.arch_inputs, args.cache), device)
        calls = {}
        for entry, (matcher, run) in built.items():
            if skipped(args, *entry, n):
                continue
            def call(run=run) -> Any:
                with torch.inference_mode(), _autocast(device, precision):
                    out = run(pair)
                _synchronize(device)
                return out
            calls[entry] = call
        for _ in range(args.warmup):
            for call in calls.values():
                call()
        times: dict[tuple[str, str], list[float]] = {entry: [] for entry in calls}
        for _ in range(args.repeats):  # interleaved: every matcher once per round
            for entry, call in calls.items():
                start = time.perf_counter()
                call()
                times[entry].append(time.perf_counter() - start)
        for entry, call in calls.items():
            row = {"model": entry[0], "variant": entry[1] + ("+bf16" if precision == "bf16"
                                                             else ""),
                   "device": device, "threads": torch.get_num_threads(), "num_keypoints": n,
                   **summarize(times[entry]), "peak_mem_mb": peak_memory_mb(call, device),
                   "allocator": allocator}
            rows.append(row)
            print(f"{row['model']:>17s} {row['variant']:>10s} {device:>5s} N={n:5d} "
                  f"{row['median_ms']:9.1f} ms  [{row['p10_ms']:.1f}, {row['p90_ms']:.1f}]  "
                  f"{row['peak_mem_mb']:8.1f} MB", flush=True)
    return rows


def bench_training(args: argparse.Namespace, device: str, allocator: str
                   ) -> list[dict[str, Any]]:
    """Forward + loss + backward of a batch of ``--train-batch`` pairs."""
    rows = []
    matchers = [(m, v) for m, v in TRAIN_MATCHERS
                if m in args.matchers and f"{m}:{v}" not in args.skip]
    built = {}
    for model, variant in matchers:
        matcher, _ = build_matcher(model, variant, input_dim(args))
        built[model, variant] = matcher.to(device).train()
    for n in args.train_sizes:
        batch = to_device(collate_pairs([make_pair(n, index % (STREET_FRAMES - 1), args.arch_inputs,
                                                   args.cache)
                                         for index in range(args.train_batch)]), device)
        calls = {}
        for entry, matcher in built.items():
            def step(matcher=matcher) -> None:
                matcher.zero_grad(set_to_none=True)
                loss = matcher.loss(matcher(batch), batch)[0]
                loss.backward()
                _synchronize(device)
            calls[entry] = step
        for _ in range(args.warmup):
            for step in calls.values():
                step()
        times: dict[tuple[str, str], list[float]] = {entry: [] for entry in calls}
        for _ in range(args.repeats):
            for entry, step in calls.items():
                start = time.perf_counter()
                step()
                times[entry].append(time.perf_counter() - start)
        for entry, step in calls.items():
            row = {"model": entry[0], "variant": entry[1], "device": device,
                   "threads": torch.get_num_threads(), "num_keypoints": n,
                   "batch": args.train_batch, **summarize(times[entry]),
                   "peak_mem_mb": peak_memory_mb(step, device), "allocator": allocator}
            rows.append(row)
            print(f"train {row['model']:>11s} {row['variant']:>5s} {device:>5s} N={n:5d} "
                  f"B={args.train_batch} {row['median_ms']:9.1f} ms", flush=True)
    return rows


def bench_real(args: argparse.Namespace, device: str = "cpu") -> list[dict[str, Any]]:
    """Median / p10 / p90 of the pretrained comparison on both real pairs at every size.

    Matchers are interleaved per (pair, N); a row whose first call took more than
    ``--slow-call-s`` gets at most ``--slow-repeats`` timed calls.
    """
    torch.set_num_threads(args.threads)
    image_set = real_image_set(args.real_images)
    features = real_features(args.cache, image_set)
    built = build_real_matchers(args)
    for module, _, _ in built.values():
        module.to(device)
    rows = []
    for pair_name in REAL_PAIRS:
        for n in args.sizes:
            pair = to_device(make_real_pair(n, pair_name, features), device)
            calls = {}
            for entry, (_, run, _) in built.items():
                if f"{entry[0]}:{entry[1]}@{n}" in args.real_skip:
                    continue

                def call(run: Callable[[dict], Any] = run) -> Any:
                    with torch.inference_mode():
                        out = run(pair)
                    _synchronize(device)
                    return out
                calls[entry] = call
            first_s: dict[tuple[str, str], float] = {}
            outputs: dict[tuple[str, str], Any] = {}
            times: dict[tuple[str, str], list[float]] = {entry: [] for entry in calls}
            rounds = [False] * args.warmup + [True] * args.repeats
            for index, timed in enumerate(rounds):
                for entry, call in calls.items():
                    slow = first_s.get(entry, 0.0) > args.slow_call_s
                    if timed and slow and len(times[entry]) >= args.slow_repeats:
                        continue
                    start = time.perf_counter()
                    outputs[entry] = call()
                    elapsed = time.perf_counter() - start
                    first_s.setdefault(entry, elapsed)
                    if timed:
                        times[entry].append(elapsed)
            for entry in calls:
                stop, kept = lightglue_diagnostics(outputs[entry])
                matches0 = torch.as_tensor(outputs[entry]["matches0"])
                row = {"pair": pair_name, "image_set": image_set, "model": entry[0],
                       "variant": entry[1], "weights": built[entry][2], "device": device,
                       "threads": torch.get_num_threads(), "num_keypoints": n,
                       "keypoints0": int(pair["keypoints0"].shape[0]),
                       "keypoints1": int(pair["keypoints1"].shape[0]),
                       "repeats": len(times[entry]), **summarize(times[entry]),
                       "stop": stop, "kept": kept, "matches": int((matches0 >= 0).sum()),
                       "allocator": "tuned" if tuned_env_active() else "default"}
                rows.append(row)
                print(f"{pair_name:>9s} {row['model']:>16s} {row['variant']:>8s} N={n:5d} "
                      f"{row['median_ms']:9.1f} ms  [{row['p10_ms']:.1f}, {row['p90_ms']:.1f}]"
                      f"  stop={stop} kept={kept} matches={row['matches']}", flush=True)
    return rows


def bench(args: argparse.Namespace) -> tuple[list[dict], list[dict]]:
    """Run the benchmark in this process (its allocator is whatever the environment set)."""
    torch.set_num_threads(args.threads)
    allocator = "tuned" if tuned_env_active() else "default"
    rows, train_rows = [], []
    runs = [("cpu", "fp32")]
    if torch.cuda.is_available() and not args.no_cuda:
        runs += [("cuda", "fp32"), ("cuda", "bf16")]
    for device, precision in runs:
        rows += bench_inference(args, device, precision, allocator)
    for device in ["cpu"] + (["cuda"] if len(runs) > 1 else []):
        if args.train_sizes:
            train_rows += bench_training(args, device, allocator)
    return rows, train_rows
