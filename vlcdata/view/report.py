"""Write the report directory: index.html (summary and episode grid), and with critic scores ranking.html,
mistakes.html and scores.json; frames under frames/. Built in a staging directory and swapped in whole, so
a crash leaves the previous report (or none), never half of one."""

from __future__ import annotations

from html import escape
from pathlib import Path
from typing import Any

from vlcdata.core.errors import UserError
from vlcdata.core.fsutil import atomic_write_json, staged_dir
from vlcdata.view import analysis, html
from vlcdata.view.source import DatasetView

MARK = ".vlc-report"  # a report directory says so: --out replaces only an empty directory or a report


def check_out(out: Path, dataset: Path) -> None:
    """--out must not be (in) the dataset, and may replace only an empty directory or an earlier report."""
    out, dataset = Path(out).resolve(), Path(dataset).resolve()
    if out == dataset or dataset in out.parents:
        raise UserError(f"--out {out} lies inside the dataset {dataset}: validate would find its files; "
                        "write the report elsewhere")
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MARK).is_file())):
        raise UserError(f"--out {out} exists and is not a vlcdata report; give a new or empty directory")


def _nav(scored: bool) -> list[tuple[str, str]]:
    nav = [("index.html", "episodes")]
    return nav + ([("ranking.html", "ranking per caption"), ("mistakes.html", "worst mistakes")] if scored else [])


def write_report(view: DatasetView, out: Path, scores: dict[str, dict[str, Any]] | None = None) -> Path:
    """Write the report for `view` (and the critic's `scores`, if given) to `out`; returns index.html."""
    check_out(out, view.directory)
    metas = [ep.meta for ep in view.episodes]
    index_of = {m["key"]: i for i, m in enumerate(metas)}
    success = {m["key"]: bool(m.get("success")) for m in metas}
    values = [v for s in (scores or {}).values() for v in s["scores"]]
    lo, hi = (min(values), max(values)) if values else (0.0, 1.0)
    name = str(view.facts["name"])
    title = name if name == view.directory.name else f"{name} ({view.directory.name})"
    with staged_dir(Path(out)) as tmp:
        (tmp / MARK).write_text("written by vlcdata view\n")
        (tmp / "frames").mkdir()
        images: dict[str, list[str]] = {}
        for i, ep in enumerate(view.episodes):
            names = []
            for j, data in enumerate(ep.strip_jpegs()):
                name = f"frames/e{i:05d}_{j:02d}.jpg"
                (tmp / name).write_bytes(data)
                names.append(name)
            images[ep.meta["key"]] = names

        def card_of(key: str, link: str = "") -> str:
            return html.card(index_of[key], view.episodes[index_of[key]].meta, images[key],
                             (scores or {}).get(key), lo, hi, link)

        body = html.summary(view.facts, len(metas), view.seen, None if scores is None else len(scores),
                            0 if scores is None else len(metas) - len(scores))
        body += "<h2>Episodes</h2>" + html.filters(metas)
        body += '<div class="grid">' + "".join(card_of(m["key"]) for m in metas) + "</div>"
        (tmp / "index.html").write_text(html.page(title, body, _nav(scores is not None), html.FILTER_JS))
        if scores is not None:
            ranked = analysis.rankings(scores, success)
            body = _ranking(ranked, scores, success, index_of, images)
            (tmp / "ranking.html").write_text(html.page(f"{title}: ranking per caption", body, _nav(True)))
            found = analysis.mistakes(scores, success)
            (tmp / "mistakes.html").write_text(html.page(f"{title}: worst mistakes",
                                                         _mistakes(found, card_of), _nav(True)))
            atomic_write_json(tmp / "scores.json", {"scores": scores, "rankings": ranked, "mistakes": found})
    return Path(out) / "index.html"


def _ranking(ranked: list[dict[str, Any]], scores: dict[str, dict[str, Any]], success: dict[str, bool],
             index_of: dict[str, int], images: dict[str, list[str]]) -> str:
    out = ["<p>Each caption's episodes by the critic's final score S(v_1:T, c), highest first. Pair accuracy: "
           "the fraction of (success, failure) pairs the critic orders correctly (ties count half). Worst "
           "captions first.</p>"]
    for r in ranked:
        acc = "n/a (needs successes and failures)" if r["pair_accuracy"] is None else f"{r['pair_accuracy']:.3f}"
        rows = []
        for rank, key in enumerate(r["keys"], 1):
            first, last = images[key][0], images[key][-1]
            badge = "s" if success[key] else "f"
            rows.append(f'<tr><td>{rank}</td><td><span class="badge {badge}">{"success" if badge == "s" else "failure"}'
                        f'</span></td><td>{scores[key]["scores"][-1]:.3f}</td><td><img src="{first}" width="40"> '
                        f'<img src="{last}" width="40"></td><td><a href="index.html#ep-{index_of[key]}">'
                        f'#{index_of[key]}</a> {escape(key)}</td></tr>')
        out.append(f"<h2>&ldquo;{escape(r['caption'])}&rdquo;</h2><p>{r['successes']} successes, "
                   f"{r['failures']} failures; pair accuracy {acc}</p><table class='rank'><tr><th>rank</th>"
                   f"<th>label</th><th>score</th><th>first, last</th><th>episode</th></tr>{''.join(rows)}</table>")
    return "".join(out)


def _mistakes(found: dict[str, list[dict[str, Any]]], card_of: Any) -> str:
    out = ["<h2>Failures that outscore a success of the same caption</h2>"]
    if not found["outscoring"]:
        out.append("<p>None: every failure scores below every success of its caption.</p>")
    for m in found["outscoring"]:
        out.append(f"<p>final score {m['margin']:+.3f} above the lowest success of &ldquo;"
                   f"{escape(m['caption'])}&rdquo; (beats {m['beaten']} successes):</p>"
                   f'<div class="pair">{card_of(m["key"], "index.html")}{card_of(m["versus"], "index.html")}</div>')
    out.append("<h2>Successes whose score drops</h2>")
    if not found["drops"]:
        out.append("<p>None: every success's score only rises.</p>")
    for m in found["drops"]:
        out.append(f"<p>falls {m['drop']:.3f} below its running maximum (lowest at frame {m['at']}):</p>"
                   f'<div class="pair">{card_of(m["key"], "index.html")}</div>')
    return "".join(out)
