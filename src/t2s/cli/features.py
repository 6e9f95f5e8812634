"""`t2s features ...`: build and inspect the frozen-encoder feature cache of a demo dataset."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.table import Table

from t2s.cli.console import print_table
from t2s.data.features import VisualForm

app = typer.Typer(help="Frozen-encoder features of every demo frame, computed once.", no_args_is_help=True)

DATA = typer.Option(..., "--data", "-d", help="A *_demo.hdf5 file or a directory of them.")
VISION = typer.Option("pooled", "--vision", help="Vision feature form: pooled (1280) or map (16x1280).")
VIEWS = typer.Option(0, "--views", min=0, help="Augmented views of every frame besides the clean one "
                     "(LIBERO's shift and colour jitter; read by training with --set train.feature_views=N).")


@app.command()
def build(data: Path = DATA, vision: VisualForm = VISION, views: int = VIEWS,
          batch_size: int = typer.Option(64, "--batch-size", help="Images per encoder call.")) -> None:
    """Encode every frame of every demo into <data dir>/features, where training reads them
    (resumable; complete caches are kept)."""
    from tqdm import tqdm

    from t2s.data.features import Encoders, build_features, open_features

    bars: list[tqdm] = []

    def progress(name: str, demos: int):
        bars.append(tqdm(total=demos, desc=name.removesuffix("_demo.hdf5")[:40], unit="demo"))
        return bars[-1].update

    start = time.perf_counter()
    encoders = Encoders(vision_form=vision, batch_size=batch_size, views=views)
    results = build_features(data, encoders=encoders, progress=progress)
    for bar in bars:
        bar.close()
    built = sum(now for _, now in results)
    print_features([open_features(path) for path, _ in results],
                   f"{built} built, {len(results) - built} already cached in {time.perf_counter() - start:.0f} s")


@app.command()
def info(data: Path = DATA, vision: VisualForm = VISION, views: int = VIEWS) -> None:
    """Show the cached features of a dataset (an error names any file still to build)."""
    from t2s.data.features import load_features

    print_features(load_features(data, vision_form=vision, views=views), "")


def print_features(features, caption: str) -> None:
    from t2s.data.features import describe

    rows = describe(features)
    table = Table(caption=caption)
    for column in ("task", "demos", "steps", "feature", "views", "MB"):
        table.add_column(column, justify="left" if column == "task" else "right")
    for row in rows:
        table.add_row(row["task"], str(row["demos"]), str(row["steps"]), row["feature"], str(row["views"]),
                      f"{row['MB']:.1f}")
    print_table(table)
