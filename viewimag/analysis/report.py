"""One static HTML page for sweeps: Figure 1, the results table, real-vs-imagined videos, saliency
maps and viewpoint statistics. Every picture is embedded (data URIs): the page works offline and
can be mailed as one file. A video larger than VIDEO_BYTES keeps every k-th frame (each shown k
times as long), so that the page of a whole grid stays small enough to commit beside its results."""

from __future__ import annotations

import argparse
import base64
import html
import io
from pathlib import Path

from PIL import Image, ImageSequence

from viewimag.analysis import results as res
from viewimag.analysis.claims import CAPTION, HEADER, cells, claims, write_claims
from viewimag.analysis.viewpoints import choices_figure
from viewimag.plotting import pyplot
from viewimag.run.logger import read_metrics

VIDEO_BYTES = 200_000

# Each image reports whether it loaded; the page's <body> says how many did (checked by the tests
# in a headless browser).
_CHECK = """<script>
window.addEventListener('load', () => {
  const imgs = [...document.images];
  const ok = imgs.filter(i => i.complete && i.naturalWidth > 0).length;
  document.body.setAttribute('data-images', ok + '/' + imgs.length);
});
</script>"""


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode()}"


def _video_uri(gif: Path, budget: int = VIDEO_BYTES) -> str:
    """The GIF as a data URI; above budget bytes, every k-th frame, k = ceil(size / budget)."""
    data = gif.read_bytes()
    k = -(-len(data) // budget)
    if k > 1:
        with Image.open(gif) as im:
            duration = im.info.get("duration", 100)
            frames = [f.copy() for f in ImageSequence.Iterator(im)][::k]
        buf = io.BytesIO()
        frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=duration * k, loop=0)
        data = buf.getvalue()
    return _data_uri(data, "image/gif")


def _figure_uri(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    pyplot().close(fig)
    return _data_uri(buf.getvalue(), "image/png")


def _img(uri: str, caption: str) -> str:
    text = html.escape(caption)
    return f'<figure><img src="{uri}" alt="{text}"><figcaption>{text}</figcaption></figure>'


def viewpoint_stats_figure(run: Path) -> str | None:
    """π's choices over the run (train episodes) and, where it learns, its entropy and agreement with the critic."""
    fig = choices_figure(read_metrics(run / "metrics.jsonl"))
    return None if fig is None else _figure_uri(fig)


def build(sweep_dirs: list[str | Path], out: str | Path) -> Path:
    sweeps = [res.load_sweep(d) for d in sweep_dirs]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    png, _ = res.figure([panel for s in sweeps for panel in res.panels(s)], out.parent / "figure1")
    results = res.table(sweeps)
    md, _ = res.write_table(results, out.parent / "results")
    caption = "test return: mean, 95% interval over seeds (clipped to the seeds' range), each seed thin"
    parts = ["<h2>Figure 1: test return</h2>", _img(_data_uri(png.read_bytes(), "image/png"), caption)]
    parts.append("<h2>Results</h2><table><tr><th>run</th><th>seeds</th><th>env steps</th>"
                 "<th>final test return ± 95%</th><th>best</th><th>success</th></tr>")
    for name, r in results["runs"].items():
        parts.append(f"<tr><td>{html.escape(name)}</td>" + "".join(f"<td>{c}</td>" for c in res.cells(r)) + "</tr>")
    parts.append("</table>")
    chose = {name: r["viewpoint"] for name, r in results["runs"].items() if "viewpoint" in r}
    if chose:
        parts.append("<p>Greedy test steps in which the target is visible:</p><table><tr><th>run</th>"
                     + "".join(f"<th>{h}</th>" for h in res.CHOICE_COLUMNS.values()) + "</tr>")
        parts += [f"<tr><td>{html.escape(name)}</td>" + "".join(f"<td>{v[k]:.0%}</td>" for k in res.CHOICE_COLUMNS)
                  + "</tr>" for name, v in chose.items()]
        parts.append("</table>")
    if rows := claims(sweeps):
        write_claims(rows, out.parent / "claims")
        parts.append(f"<h2>The paper's claims</h2><p>{html.escape(CAPTION)}</p><table><tr>"
                     + "".join(f"<th>{html.escape(h)}</th>" for h in HEADER) + "</tr>")
        parts += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells(r)) + "</tr>" for r in rows]
        parts.append("</table>")
    videos, saliency, stats = [], [], []
    for sweep in sweeps:
        for name in sweep["presets"]:
            run = Path(sweep["dir"]) / name / "seed0"
            gifs = sorted((run / "videos").glob("test-*.gif"))
            if gifs:
                videos.append(_img(_video_uri(gifs[-1]), f"{name}: last test episode"))
            for sal in sorted(run.glob("saliency*.png")):
                saliency.append(_img(_data_uri(sal.read_bytes(), "image/png"), f"{name}: {sal.name}"))
            if (run / "metrics.jsonl").exists() and (uri := viewpoint_stats_figure(run)):
                stats.append(_img(uri, f"{name}: viewpoint statistics"))
    for title, items in (("Real and imagined views (test episodes)", videos), ("Saliency", saliency),
                         ("Viewpoint statistics", stats)):
        if items:
            parts.append(f"<h2>{title}</h2>" + "".join(items))
    names = ", ".join(s["grid"] for s in sweeps)
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>viewimag report: {html.escape(names)}</title>"
            "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}figure{display:inline-block;margin:6px}"
            "img{max-width:100%}table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 8px}</style>"
            f"{_CHECK}</head><body><h1>viewimag report: {html.escape(names)}</h1>{''.join(parts)}"
            f"<p>Table as markdown: {html.escape(str(md))}</p></body></html>")
    out.write_text(page)
    return out


# The command line: ``viewimag report``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", nargs="+", required=True, help="sweep directories")
    p.add_argument("--out", help=".html (default: <first sweep>/report.html)")


def main(args: argparse.Namespace) -> None:
    print(build(args.runs, args.out or Path(args.runs[0]) / "report.html"))
