"""Reports of bench/bench.py: markdown tables, CSV files and the log-log plot."""

from __future__ import annotations

import argparse
import csv
import datetime
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench_inputs import REAL_LONGER_SIDE, REAL_MAX_KEYPOINTS, REAL_PAIRS, STREET_SIZE
from bench_matchers import LIGHTGLUE_MODES, REAL_REFERENCE


COLUMNS = ("model", "variant", "device", "threads", "num_keypoints", "median_ms", "p10_ms",
           "p90_ms", "peak_mem_mb", "allocator")


# Reports ------------------------------------------------------------------------------------

def _markdown_table(rows: list[dict[str, Any]], with_ratio: bool) -> list[str]:
    header = ["model", "variant", "N", "median ms", "p10 ms", "p90 ms", "peak MB"]
    if with_ratio:
        header.append("x kornia LG full")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    # bf16 rows are compared with kornia's bf16 row, fp32 rows with its fp32 row.
    reference = {(r["device"], r["num_keypoints"], r["variant"].endswith("bf16")): r["median_ms"]
                 for r in rows
                 if r["model"] == "kornia_lightglue" and r["variant"].startswith("full")}
    for row in sorted(rows, key=lambda r: (r["num_keypoints"], r["median_ms"])):
        cells = [row["model"], row["variant"], str(row["num_keypoints"]),
                 f"{row['median_ms']:.1f}", f"{row['p10_ms']:.1f}", f"{row['p90_ms']:.1f}",
                 f"{row['peak_mem_mb']:.0f}"]
        if with_ratio:
            ref = reference.get((row["device"], row["num_keypoints"],
                                 row["variant"].endswith("bf16")))
            cells.append(f"{ref / row['median_ms']:.2f}" if ref else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


INPUT_NOTES = {
    "street": (f"street frames rendered by dg_plugin.sim ({STREET_SIZE[0]}x{STREET_SIZE[1]}, "
               "seed 0, consecutive frames at 10 Hz), OpenCV SIFT with 128-D RootSIFT "
               "(dg_plugin.features.extract), the N strongest keypoints per image (padded with "
               "the right view's strongest where the left view has fewer); D=128 for every "
               "matcher, the learned ones (kornia's LightGlue included) with their linear "
               "input projection 128 -> 256, so the layers run at d=256."),
    "random": "dg_plugin.synthetic temporal pairs cut or padded to N keypoints per image, D=256.",
}


def growth_table(rows: list[dict[str, Any]]) -> list[str]:
    """Median time ratio between consecutive sizes, and peak MB per 1000 keypoints, per matcher."""
    series: dict[tuple[str, str], dict[int, dict]] = {}
    for row in rows:
        series.setdefault((row["model"], row["variant"]), {})[row["num_keypoints"]] = row
    sizes = sorted({row["num_keypoints"] for row in rows})
    steps = list(zip(sizes, sizes[1:]))
    header = (["model", "variant"] + [f"time {b}/{a}" for a, b in steps]
              + [f"peak MB/1k kp at {n}" for n in sizes])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for (model, variant), by_size in sorted(series.items()):
        cells = [model, variant]
        for a, b in steps:
            cells.append(f"{by_size[b]['median_ms'] / by_size[a]['median_ms']:.2f}"
                         if a in by_size and b in by_size else "-")
        for n in sizes:
            cells.append(f"{by_size[n]['peak_mem_mb'] / n * 1000:.0f}" if n in by_size else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def real_ratios(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (pair, N, device): DynamicGlue's median, kornia's pretrained LightGlue's adaptive and
    full-depth medians and stops, and the ratios ``LightGlue ms / DynamicGlue ms`` (> 1:
    DynamicGlue is faster)."""
    by_key = {(r["pair"], r["num_keypoints"], r["device"], r["model"], r["variant"]): r
              for r in rows}
    ratios = []
    for pair, n, device in dict.fromkeys((r["pair"], r["num_keypoints"], r["device"])
                                         for r in rows):
        dynamicglue = by_key.get((pair, n, device, "dynamicglue", "fast"))
        if dynamicglue is None:
            continue
        entry = {"pair": pair, "num_keypoints": n, "device": device, "dynamicglue": dynamicglue}
        for variant in LIGHTGLUE_MODES:
            reference = by_key.get((pair, n, device, REAL_REFERENCE, variant))
            entry[variant] = reference
            entry[f"x_{variant}"] = (reference["median_ms"] / dynamicglue["median_ms"]
                                     if reference else None)
        ratios.append(entry)
    return ratios


def _ms(row: dict[str, Any] | None) -> str:
    if row is None:
        return "-"
    return f"{row['median_ms']:.1f} ({row['p10_ms']:.1f}-{row['p90_ms']:.1f})"


def _cell(value: Any, digits: int = 0) -> str:
    if value is None or value == "":
        return "-"
    return f"{float(value):.{digits}f}" if isinstance(value, float) else str(value)


def real_markdown(rows: list[dict[str, Any]], note: str) -> list[str]:
    """The section "Against the pretrained LightGlue (real DISK keypoints)" of ``bench.md``."""
    lines = ["## Against the pretrained LightGlue (real DISK keypoints)", "", note, "",
             "| pair | N | keypoints 0 / 1 | DynamicGlue fast ms (p10-p90) | LightGlue adaptive "
             "ms (p10-p90) | stop | kept | LightGlue full ms (p10-p90) | stop | x adaptive | "
             "x full |", "|" + "---|" * 11]
    for entry in real_ratios(rows):
        dynamicglue, adaptive, full = entry["dynamicglue"], entry["adaptive"], entry["full"]
        lines.append("| " + " | ".join([
            entry["pair"] + ("" if entry["device"] == "cpu" else f" ({entry['device']})"),
            str(entry["num_keypoints"]),
            f"{dynamicglue['keypoints0']} / {dynamicglue['keypoints1']}", _ms(dynamicglue),
            _ms(adaptive), _cell(adaptive and adaptive["stop"]),
            _cell(adaptive and adaptive["kept"]), _ms(full), _cell(full and full["stop"]),
            _cell(entry["x_adaptive"], 2), _cell(entry["x_full"], 2)]) + " |")
    lines += ["", "Every row (stop: layers run of 9; kept: keypoints per image in the last layer "
                  "run, mean of the two images; matches: mutual matches above the filter "
                  "threshold):", "",
              "| pair | model | variant | weights | N | keypoints 0 / 1 | repeats | median ms | "
              "p10 ms | p90 ms | stop | kept | matches |", "|" + "---|" * 13]
    for row in rows:
        lines.append("| " + " | ".join([
            row["pair"], row["model"], row["variant"] + ("" if row["device"] == "cpu"
                                                         else f" ({row['device']})"),
            row["weights"], str(row["num_keypoints"]),
            f"{row['keypoints0']} / {row['keypoints1']}", str(row["repeats"]),
            f"{row['median_ms']:.1f}", f"{row['p10_ms']:.1f}", f"{row['p90_ms']:.1f}",
            _cell(row["stop"]), _cell(row["kept"]), str(row["matches"])]) + " |")
    lines.append("")
    return lines


def real_inputs_note(features: dict[str, np.ndarray], args: argparse.Namespace) -> str:
    """What the real section measured: photographs, detector, weights, repeats."""
    pairs = "; ".join(f"{pair}: {features[f'name_{pair}0']} -> {features[f'name_{pair}1']}"
                      for pair in REAL_PAIRS)
    weights = ("random (its cost does not depend on them)"
               if args.dynamicglue_weights in (None, "random") else args.dynamicglue_weights)
    return (f"Photographs: {features['image_set']} set ({pairs}), upscaled to a longer side of "
            f"{REAL_LONGER_SIDE} px; DISK ({features['extractor']}, the authors' weights, "
            f"window 5, score > 0) detected up to {REAL_MAX_KEYPOINTS} keypoints once, the N "
            f"strongest per image are kept (a view with fewer keeps all: see 'keypoints'). "
            f"LightGlue: the authors' DISK weights (lightglue-disk), kornia's implementation for "
            f"the ratio columns, adaptive = the shipped depth_confidence 0.95 / width_confidence "
            f"0.99, full = both -1. DynamicGlue: native fast path, input_dim 128, weights "
            f"{weights}. Median of {args.repeats} interleaved repeats "
            f"after {args.warmup} warm-up(s); rows whose first call took more than "
            f"{args.slow_call_s:g} s: at most {args.slow_repeats} (see 'repeats'). "
            f"'x adaptive' / 'x full' = LightGlue ms / DynamicGlue ms (> 1: DynamicGlue is "
            f"faster).")


def write_markdown(path: Path, rows: list[dict], train_rows: list[dict],
                   args: argparse.Namespace, real_rows: list[dict] | None = None,
                   real_note: str = "") -> None:
    """``bench.md``: the random-weight tables of the architecture inputs (street / random) and,
    with real rows, the section against the pretrained LightGlue."""
    lines = [f"# Matcher benchmark ({datetime.datetime.now():%Y-%m-%d %H:%M})", "",
             f"torch {torch.__version__}, {args.threads} threads, {os.cpu_count()} CPUs visible, "
             f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}, "
             f"load average {' '.join(f'{v:.1f}' for v in os.getloadavg())} at the end.", ""]
    if rows or train_rows:
        lines += [
            "Random-weight tables: they measure the architecture, not trained models. "
            f"Median of {args.repeats} interleaved repeats after {args.warmup} warm-up(s). "
            "Random (untrained) weights at the published sizes (9 layers, d=256, 4 heads; "
            "SuperGlue 100 Sinkhorn iterations); kornia's adaptive LightGlue with random "
            "weights stops and prunes arbitrarily, so its row means little. "
            f"Inputs: {INPUT_NOTES[args.arch_inputs]} "
            "Peak MB: RSS above the pre-call RSS after malloc_trim (psutil, 1 ms sampling), "
            "CUDA: max_memory_allocated. 'x kornia LG full': kornia full-depth median / row "
            "median (> 1 is faster).", ""]
    for (device, allocator) in sorted({(r["device"], r["allocator"]) for r in rows}):
        lines += [f"## Inference, random weights, {device}, {allocator} allocator", ""]
        subset = [r for r in rows if r["device"] == device and r["allocator"] == allocator]
        lines += _markdown_table(subset, with_ratio=True)
        lines += ["", f"Growth per size step (median time ratio; linear = 2.0 per doubling) and "
                      f"peak memory per 1000 keypoints, {device}, {allocator} allocator:", ""]
        lines += growth_table(subset)
        lines.append("")
    for (device, allocator) in sorted({(r["device"], r["allocator"]) for r in train_rows}):
        lines += [f"## Training step, random weights (forward + loss + backward, batch of "
                  f"{args.train_batch} pairs), {device}, {allocator} allocator", ""]
        lines += _markdown_table([r for r in train_rows if r["device"] == device
                                  and r["allocator"] == allocator], with_ratio=False)
        lines.append("")
    if real_rows:
        lines += real_markdown(real_rows, real_note)
    path.write_text("\n".join(lines))


def _series(rows: list[dict]) -> dict[str, list[tuple[int, float]]]:
    series: dict[str, list[tuple[int, float]]] = {}
    for row in rows:
        label = f"{row['model']} {row['variant']} ({row['device']}, {row['allocator']})"
        series.setdefault(label, []).append((row["num_keypoints"], row["median_ms"]))
    return {label: sorted(points) for label, points in series.items()}


def write_plot(path: Path, rows: list[dict]) -> None:
    """Log-log median time against keypoints; matplotlib when installed, else OpenCV drawing."""
    series = _series(rows)
    if not series:
        return
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        _write_plot_cv2(path, series)
        return
    figure, axis = plt.subplots(figsize=(8, 5.5))
    for label, points in series.items():
        axis.plot(*zip(*points), marker="o", label=label)
    axis.set_xscale("log", base=2)
    axis.set_yscale("log")
    axis.set_xlabel("keypoints per image")
    axis.set_ylabel("median forward time (ms)")
    axis.grid(True, which="both", alpha=0.3)
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def _write_plot_cv2(path: Path, series: dict[str, list[tuple[int, float]]]) -> None:
    import cv2
    width, height, left, right, top, bottom = 1100, 700, 90, 380, 30, 60
    image = np.full((height, width, 3), 255, np.uint8)
    xs = [math.log2(x) for points in series.values() for x, _ in points]
    ys = [math.log10(max(y, 1e-3)) for points in series.values() for _, y in points]
    x_low, x_high = min(xs) - 0.2, max(xs) + 0.2
    y_low, y_high = math.floor(min(ys)), math.ceil(max(ys))

    def to_pixel(x: float, y: float) -> tuple[int, int]:
        u = left + (math.log2(x) - x_low) / max(x_high - x_low, 1e-9) * (width - left - right)
        v = (height - bottom - (math.log10(max(y, 1e-3)) - y_low) / max(y_high - y_low, 1e-9)
             * (height - top - bottom))
        return int(round(u)), int(round(v))

    font = cv2.FONT_HERSHEY_SIMPLEX
    for decade in range(y_low, y_high + 1):
        _, v = to_pixel(2 ** x_low, 10 ** decade)
        cv2.line(image, (left, v), (width - right, v), (220, 220, 220), 1)
        cv2.putText(image, f"1e{decade} ms", (5, v + 5), font, 0.45, (0, 0, 0), 1)
    for x in sorted({x for points in series.values() for x, _ in points}):
        u, _ = to_pixel(x, 10 ** y_low)
        cv2.line(image, (u, top), (u, height - bottom), (220, 220, 220), 1)
        cv2.putText(image, str(x), (u - 15, height - bottom + 20), font, 0.45, (0, 0, 0), 1)
    cv2.putText(image, "keypoints per image (log2)", (left + 200, height - 15), font, 0.55,
                (0, 0, 0), 1)
    colours = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
               (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
               (0, 0, 0), (174, 199, 232), (255, 187, 120), (152, 223, 138), (255, 152, 150),
               (197, 176, 213), (196, 156, 148), (219, 219, 141)]
    for index, (label, points) in enumerate(series.items()):
        colour = colours[index % len(colours)][::-1]  # RGB -> BGR
        pixels = [to_pixel(x, y) for x, y in points]
        for a, b in zip(pixels, pixels[1:]):
            cv2.line(image, a, b, colour, 2, cv2.LINE_AA)
        for p in pixels:
            cv2.circle(image, p, 4, colour, -1, cv2.LINE_AA)
        y_text = top + 20 + 22 * index
        cv2.line(image, (width - right + 15, y_text - 4), (width - right + 40, y_text - 4),
                 colour, 3)
        cv2.putText(image, label, (width - right + 45, y_text), font, 0.42, (0, 0, 0), 1)
    cv2.imwrite(str(path), image)


def write_csv(path: Path, rows: list[dict], columns: tuple[str, ...] = COLUMNS) -> None:
    """``rows`` as CSV with ``columns`` (floats with 3 decimals, None empty)."""
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.3f}" if isinstance(v, float) else "" if v is None else v)
                             for k, v in row.items()})


def read_csv(path: Path) -> list[dict]:
    rows = []
    with path.open() as handle:
        for row in csv.DictReader(handle):
            for key in ("threads", "num_keypoints"):
                row[key] = int(row[key])
            for key in ("median_ms", "p10_ms", "p90_ms", "peak_mem_mb"):
                row[key] = float(row[key])
            rows.append(row)
    return rows


def read_real_csv(path: Path) -> list[dict]:
    """``real.csv`` back, with numbers as numbers (empty ``stop`` / ``kept``: None)."""
    rows = []
    with path.open() as handle:
        for row in csv.DictReader(handle):
            for key in ("threads", "num_keypoints", "keypoints0", "keypoints1", "repeats",
                        "matches"):
                row[key] = int(row[key])
            for key in ("median_ms", "p10_ms", "p90_ms"):
                row[key] = float(row[key])
            row["stop"] = int(row["stop"]) if row["stop"] else None
            row["kept"] = float(row["kept"]) if row["kept"] else None
            rows.append(row)
    return rows
