"""The report's pages as HTML strings: no external asset, no network; frames are JPEG files beside the pages,
curves are inline SVG, the grid's filter is a few lines of inline script."""

from __future__ import annotations

import json
from html import escape
from typing import Any

THUMB = 48  # px: one strip frame (two cards a row in a 1280 px window)
CURVE_H = 56

STYLE = """
body{font:14px/1.4 system-ui,sans-serif;margin:16px;color:#222;background:#fafafa}
nav a{margin-right:12px} table{border-collapse:collapse;margin:6px 0 14px} td,th{border:1px solid #ccc;
padding:2px 8px;text-align:right} th{background:#eee} td:first-child,th:first-child{text-align:left}
.grid{display:flex;flex-wrap:wrap;gap:10px} .ep{background:#fff;border:1px solid #ccc;border-radius:4px;
padding:6px;width:fit-content} .strip{display:flex;gap:0} .strip img{width:THUMBpx;height:THUMBpx;
object-fit:cover;display:block} .badge{padding:0 6px;border-radius:3px;color:#fff;font-weight:600}
.s{background:#2a7d2a} .f{background:#b03030} .cap{max-width:CAPWpx;font-style:italic}
.src{color:#666;font-size:12px;max-width:CAPWpx;overflow-wrap:anywhere} svg.curve{display:block;
background:#f3f3f3} .filters select{margin-right:10px} .pair{display:flex;gap:12px;flex-wrap:wrap;
margin-bottom:12px} table.left td{text-align:left} details{margin:6px 0}
pre{background:#eee;padding:6px;overflow-x:auto;max-width:100%}
""".replace("THUMB", str(THUMB)).replace("CAPW", str(THUMB * 12))

FILTER_JS = """
(function(){
  var sel = document.querySelectorAll('.filters select');
  var cards = document.querySelectorAll('.grid .ep');
  function apply(){
    var want = {}; sel.forEach(function(s){ want[s.name] = s.value; });
    var shown = 0;
    cards.forEach(function(c){
      var ok = Object.keys(want).every(function(k){ return !want[k] || c.dataset[k] === want[k]; });
      c.style.display = ok ? '' : 'none'; if (ok) shown++;
    });
    document.getElementById('shown').textContent = shown + ' of ' + cards.length + ' episodes shown';
  }
  sel.forEach(function(s){ s.addEventListener('change', apply); });
  apply();
})();
"""


def page(title: str, body: str, nav: list[tuple[str, str]], script: str = "") -> str:
    links = "".join(f'<a href="{escape(href)}">{escape(text)}</a>' for href, text in nav)
    js = f"<script>{script}</script>" if script else ""
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{escape(title)}</title>'
            f'<link rel="icon" href="data:,"><style>{STYLE}</style></head><body><nav>{links}</nav>'
            f"<h1>{escape(title)}</h1>{body}{js}</body></html>\n")


def counts_table(table: dict[str, dict[str, Any]], first: str) -> str:
    rows = "".join(f"<tr><td>{escape(str(k))}</td><td>{c.get('episodes', 0)}</td><td>{c.get('successes', 0)}</td>"
                   f"<td>{c.get('failures', 0)}</td><td>{c.get('frames', 0)}</td></tr>" for k, c in table.items())
    return (f"<table><tr><th>{escape(first)}</th><th>episodes</th><th>successes</th><th>failures</th>"
            f"<th>frames</th></tr>{rows}</table>")


def summary(facts: dict[str, Any], shown: int, seen: int, scored: int | None, unscored: int) -> str:
    t, fr = facts["totals"], facts["frames"]
    size = f"{fr.get('width')}x{fr.get('height')}" if fr.get("width") else "unknown"
    items = [f"storage: {escape(str(facts['storage']))}",
             f"{t['episodes']} episodes: {t['successes']} successes, {t['failures']} failures; {t['frames']} frames",
             f"frames: {fr.get('stored_frames') or 'variable'} stored per episode, {size} RGB"
             + "".join(f", {k} {escape(str(fr[k]))}" for k in ("fps", "camera") if fr.get(k) is not None),
             f"{facts['bytes']:,} bytes" + (f" in {facts['files']} files" if facts.get("files") else ""),
             f"this report shows {shown} of the {seen} episodes read (sampled per task and outcome)"]
    if facts.get("license"):
        items.append(f"license: {escape(str(facts['license']))}")
    if scored is not None:
        items.append(f"critic scores for {scored} episodes" + (f" ({unscored} left out: no caption known for "
                                                              "their task)" if unscored else ""))
    out = ["<h2>Summary</h2><ul>" + "".join(f"<li>{i}</li>" for i in items) + "</ul>",
           "<h3>Per split</h3>", counts_table(facts["by_split"], "split"),
           "<h3>Per task</h3>", counts_table(facts["by_task"], "task")]
    if facts.get("by_dataset") and len(facts["by_dataset"]) > 1:
        out += ["<h3>Per source dataset</h3>", counts_table(facts["by_dataset"], "dataset")]
    rejected = facts.get("rejected") or []
    out.append(f"<h3>Rejected source items ({len(rejected)})</h3>")
    if rejected:
        rows = "".join(f"<tr><td>{escape(str(r.get('item', '')))}</td><td>{escape(str(r.get('reason', '')))}</td></tr>"
                       for r in rejected[:200])
        more = f"<p>... and {len(rejected) - 200} more (manifest.json lists all)</p>" if len(rejected) > 200 else ""
        out.append(f'<table class="left"><tr><th>item</th><th>reason</th></tr>{rows}</table>{more}')
    if facts.get("command"):
        out.append(f"<h3>How it was made</h3><pre>{escape(str(facts['command']))}</pre>")
    sources = facts.get("sources") or {}
    if sources:
        out.append(f"<details><summary>Sources ({len(sources)})</summary>")
        for name, info in sources.items():
            lines = "".join(f"<li>{escape(str(k))}: {escape(str(v))}</li>" for k, v in info.items() if k != "citation")
            out.append(f"<h4>{escape(str(name))}</h4><ul>{lines}</ul>")
        out.append("</details>")
    return "".join(out)


def curve(scores: list[float], lo: float, hi: float, n_slots: int) -> str:
    """Inline SVG of the prefix scores on the report's common scale: one point under each strip frame (the
    critic scores the strip's positions; a critic with another frame count spreads its points evenly)."""
    w = THUMB * n_slots
    step = w / max(len(scores), 1)
    span = (hi - lo) or 1.0
    xy = [(step * (i + 0.5), CURVE_H - 4 - (CURVE_H - 8) * (v - lo) / span) for i, v in enumerate(scores)]
    pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in xy)
    dots = "".join(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="2.5"><title>t{i}: {v:.3f}</title></circle>'
                   for i, ((x, y), v) in enumerate(zip(xy, scores, strict=True)))
    return (f'<svg class="curve" width="{w}" height="{CURVE_H}" viewBox="0 0 {w} {CURVE_H}">'
            f'<polyline fill="none" stroke="#1f5fbf" stroke-width="2" points="{pts}"/>{dots}'
            f'<text x="2" y="10" font-size="9">{hi:.2f}</text><text x="2" y="{CURVE_H - 2}" font-size="9">'
            f"{lo:.2f}</text></svg>")


def card(i: int, meta: dict[str, Any], images: list[str], score: dict[str, Any] | None, lo: float, hi: float,
         link: str = "") -> str:
    ok = bool(meta.get("success"))
    cap = meta.get("caption")
    caption = escape(cap) if cap else "(no caption: a negative)"
    scored = ""
    if score is not None:
        scored = (f"<div>critic: <b>{score['scores'][-1]:.3f}</b> for &ldquo;{escape(score['caption'])}&rdquo;</div>"
                  + curve(score["scores"], lo, hi, len(images)))
    imgs = "".join(f'<img src="{escape(src)}" alt="frame {j}" loading="lazy">' for j, src in enumerate(images))
    name = f'<a href="{escape(link)}#ep-{i}">#{i}</a>' if link else f"#{i}"
    return (f'<div class="ep" id="ep-{i}" data-task="{escape(str(meta.get("task") or ""))}" '
            f'data-split="{escape(str(meta.get("split") or ""))}" data-outcome="{"success" if ok else "failure"}">'
            f'<div>{name} <span class="badge {"s" if ok else "f"}">{"success" if ok else "failure"}</span> '
            f'{escape(str(meta.get("task") or ""))} &middot; {escape(str(meta.get("split") or ""))}</div>'
            f'<div class="cap">{caption}</div><div class="strip">{imgs}</div>{scored}'
            f'<div class="src">{escape(str(meta.get("source") or ""))}/{escape(str(meta.get("dataset") or ""))} '
            f'&middot; {escape(str(meta["key"]))}</div></div>')


def filters(metas: list[dict[str, Any]]) -> str:
    def select(name: str, values: list[str]) -> str:
        opts = "".join(f'<option value="{escape(v)}">{escape(v)}</option>' for v in values)
        return f'<label>{name} <select name="{name}"><option value="">all</option>{opts}</select></label>'

    return ('<div class="filters">' + select("task", sorted({str(m.get("task") or "") for m in metas}))
            + select("split", sorted({str(m.get("split") or "") for m in metas}))
            + select("outcome", ["success", "failure"]) + '<span id="shown"></span></div>')


def data_json(obj: Any) -> str:
    """JSON safe inside a <script> element (no `</script>` can close it early)."""
    return json.dumps(obj, sort_keys=True).replace("</", "<\\/")
