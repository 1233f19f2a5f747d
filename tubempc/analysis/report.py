"""A one-page HTML report of a recorded run (:class:`~tubempc.analysis.load.RunLog`), its
figures and its tables.

- :func:`render_figures` / :func:`figures`: the run's figures as its kind draws them
  (:meth:`~tubempc.loop.spec.RunSpec.figures`: the robot's in :mod:`tubempc.kinds.robot.figures`,
  a system's in :mod:`tubempc.kinds.system.figures`), as PNG bytes or files (the demo
  launcher writes them);
- :func:`render_html` / :func:`write_report` build ONE self-contained HTML page: figures embedded
  as base64 PNG, inline CSS, no script and no external asset, so it opens anywhere, offline;
- :func:`text_report` is the table ``tubempc analyze`` prints.
"""

from __future__ import annotations

import base64
import html
import time
from pathlib import Path

from .. import kinds
from ..loop.spec import RunSpec
from ..wire.keys import robot_order
from .drawing import COLOURS
from .load import RunLog

__all__ = ["figures", "render_figures", "render_html", "write_report", "text_report"]


def render_figures(run: RunLog, design=None) -> list[tuple[str, str, str, bytes]]:
    """Every figure as ``(stem, title, caption, PNG bytes)``, as the run's kind draws them
    (:meth:`~tubempc.loop.spec.RunSpec.figures`; ``design``: the run's artefact, if at hand).
    A recording that does not say what it ran gets the robot's figures, each one that cannot
    be drawn replaced by a note."""
    if run.spec is not None:
        return run.spec.figures(run, design)
    return kinds.fallback().unannounced_figures(run)


def figures(run: RunLog, out_dir, design=None) -> list[Path]:
    """Write the report's figures as ``report_<name>.png`` in ``out_dir``; return the paths
    (``design``: a system's design, for its sets figure)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    made = render_figures(run, design)
    for stem, _t, _c, png in made:
        p = out / f"report_{stem}.png"
        p.write_bytes(png)
        paths.append(p)
    return paths


# ---------------------------------------------------------------------------------------------
# tables


def _f(x, digits: int = 3) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def _steps_text(steps, limit: int = 12) -> str:
    steps = list(steps)
    if not steps:
        return "none"
    text = ", ".join(str(s) for s in steps[:limit])
    return f"{len(steps)}: {text}{', …' if len(steps) > limit else ''}"


def _by_robot(head: list[str], rows: list[list[str]]) -> tuple[list[str], list[list[str]]]:
    """A table of robots as columns turned into one row per robot (for a fleet: a hundred
    columns would not fit a page)."""
    return ["robot", *(r[0] for r in rows)], [
        [robot, *(r[i + 1] for r in rows)] for i, robot in enumerate(head[1:])
    ]


def _fleet_table(head: list[str], rows: list[list[str]]):
    return _by_robot(head, rows) if len(head) - 1 > len(COLOURS) else (head, rows)


def _metric_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    met = summary.get("metrics")
    if not met:
        return [], []
    robots = met["robots"] if "robots" in met else {next(iter(summary["per_robot"]), "r0"): met}
    if not robots:
        return [], []
    robots = {r: robots[r] for r in sorted(robots, key=robot_order)}
    head = ["metric", *robots]

    kind = (summary.get("run") or {}).get("kind")
    rows_of = kinds.named(kind).metric_rows if kind else RunSpec.metric_rows
    per = {r: dict(rows_of(mm)) for r, mm in robots.items()}
    labels = [label for label, _ in rows_of(next(iter(robots.values())))]
    return head, [[label, *[p.get(label, "–") for p in per.values()]] for label in labels]


def _pct(d: dict, digits: int = 3) -> str:
    if not d.get("n"):
        return "–"
    return f"{d['p50']:.{digits}f} / {d['p99']:.{digits}f} / {d['max']:.{digits}f}"


def _robot_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    per = {r: summary["per_robot"][r] for r in sorted(summary["per_robot"], key=robot_order)}
    head = ["", *per]

    def row(name, get):
        return [name, *[get(p) for p in per.values()]]

    rows = [
        row("states / commands / diagnostics",
            lambda p: f"{p['states']} / {p['commands']} / {p['diagnostics']}"),
        row("loop latency p50 / p99 / max [ms]", lambda p: _pct(p["loop_latency_ms"], 2)),
        row("controller step p50 / p99 / max [ms]", lambda p: _pct(p["compute_time_ms"]["step"])),
        row("QP solve p50 / p99 / max [ms]", lambda p: _pct(p["compute_time_ms"]["qp"])),
        row("tube update p50 / p99 / max [ms]", lambda p: _pct(p["compute_time_ms"]["tube"])),
        row("QP iterations p50 / p99 / max", lambda p: _pct(p["qp_iterations"], 0)),
        row("sequence gaps state / cmd / diag",
            lambda p: "{state} / {cmd} / {diag}".format(**p["seq_gaps"])),
        row("infeasible steps", lambda p: _steps_text(p["infeasible_steps"])),
        row("fallback steps", lambda p: _steps_text(
            f"{k} ({v})" for k, v in p["fallback_steps"].items())),
        row("steps without a command", lambda p: _steps_text(p["unanswered_steps"])),
        row("duplicate commands", lambda p: str(p["duplicate_commands"])),
        row("commands not applied by the plant", lambda p: "{} {}".format(
            p.get("commands_not_applied", 0),
            _steps_text(p.get("not_applied_steps", [])) if p.get("not_applied_steps") else "")),
    ]  # fmt: skip
    return head, rows


def _signature_text(sig: dict | None) -> str:
    if not sig:
        return "–"
    return sig["text"].upper() if sig["status"] == "tampered" else sig["text"]


def _recording_rows(summary: dict) -> list[list[str]]:
    rec = summary["recording"]
    cov = summary.get("coverage") or {}
    rows = [
        ["file", rec["path"]],
        ["file complete", "yes" if rec["complete"] else "NO"],
        ["the whole run", ("yes: " if cov.get("vouches") else "NO, ") + cov.get("text", "–")],
        ["signature", _signature_text(rec.get("signature"))],
        ["self-consistent",
         ((summary.get("integrity") or {}).get("agreement") or {}).get("text", "–")],
        ["messages read", str(rec["messages"])
         + (f" of {rec['expected_messages']}" if rec["expected_messages"] is not None else "")],
        ["time span read [s]", _f(rec["duration_s"], 3)],
        ["bytes read / file size", f"{rec['good_bytes']} / {rec['file_bytes']}"],
        ["writer", rec["writer"]],
    ]  # fmt: skip
    if not rec["complete"]:
        rows.append(["stopped by", rec["error"] or "–"])
        rows.append(["lost", _loss_text(rec)])
    if rec["invalid"] or rec["decode_errors"] or rec["orphans"]:
        rows.append([
            "invalid / undecodable / orphan",
            f"{rec['invalid']} / {rec['decode_errors']} / {rec['orphans']}",
        ])  # fmt: skip
    return rows


def _loss_text(rec: dict) -> str:
    text = f"{rec['trailing_bytes']} bytes after the last complete chunk are unreadable"
    if rec.get("loss_bound_s") is not None:
        text += f"; at most the last {rec['loss_bound_s']:g} s of messages (the flush interval)"
    return text


def _run_rows(summary: dict) -> list[list[str]]:
    run = summary["run"]
    ev = summary["events"]
    return [
        [run.get("noun") or "scenario", str(run.get("name") or "unknown (no run info)")],
        ["controller / horizon", f"{run['controller']} / N = {run['horizon']}"],
        ["clock", str(run["clock"] or "–")],
        ["robots", ", ".join(run["robots"]) or "–"],
        ["design hash", (run["design_hash"] or "–")[:16]],
        ["restarts / services died", f"{ev['restarts']} / {ev['services_died']}"],
        ["safe stops / errors / peers lost",
         f"{ev['safe_stops']} / {ev['errors']} / {ev['peers_lost']}"],
    ]  # fmt: skip


def _plain_table(head: list[str], rows: list[list[str]], text_cols: tuple = ()) -> str:
    """Columns aligned right (numbers), except the first and ``text_cols``; a table without a
    header is a key / value list, aligned left."""
    allrows = ([head] if head else []) + rows
    widths = [max(len(r[i]) for r in allrows) for i in range(len(allrows[0]))]
    left = set(text_cols) | {0} | (set(range(len(widths))) if not head else set())
    lines = []
    for n, r in enumerate(allrows):
        lines.append("  ".join(c.ljust(w) if i in left else c.rjust(w)
                               for i, (c, w) in enumerate(zip(r, widths))).rstrip())  # fmt: skip
        if head and n == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def text_report(summary: dict) -> str:
    """The human-readable tables of ``tubempc analyze`` (from :meth:`RunLog.summary`)."""
    parts = ["Recording", _plain_table([], _recording_rows(summary)), "", "Run",
             _plain_table([], _run_rows(summary))]  # fmt: skip
    head, rows = _fleet_table(*_metric_rows(summary))
    if rows:
        parts += ["", "Metrics (as simulate --json)", _plain_table(head, rows)]
    else:
        parts += ["", "Metrics: not available (the recording has no run info, so no scenario)"]
    if summary["per_robot"]:
        head, rows = _fleet_table(*_robot_rows(summary))
        parts += ["", "Loop, compute time and steps",
                  _plain_table(head, rows, text_cols=tuple(range(len(head))))]  # fmt: skip
    integrity = summary.get("integrity") or {}
    warnings = []
    for topic, n in (integrity.get("multiple_publishers") or {}).items():
        warnings.append(f"WARNING: {topic}: messages from {n} publishers at once (one expected)")
    if integrity.get("run_info_conflicts"):
        warnings.append(f"WARNING: {integrity['run_info_conflicts']} run info(s) other than the "
                        "verified one (the run's states carry its nonce): not used")  # fmt: skip
    agreement = integrity.get("agreement") or {}
    if agreement.get("agrees") is False:
        warnings.append("WARNING: the controller's errors and the plant's states disagree ("
                        f"{agreement['text']}): the record was changed after the fact")
    if warnings:
        parts += ["", "Integrity", *warnings]
    chans = summary["channels"]
    if chans:
        parts += [
            "",
            "Messages per channel",
            _plain_table(["channel", "messages"], [[k, str(v)] for k, v in chans.items()]),
        ]
    notable = [e for e in summary["events"]["list"] if e["kind"] not in ("started", "stopped")]
    if notable:
        parts += [
            "",
            "Events (other than started / stopped)",
            _plain_table(
                ["t [s]", "service", "kind", "text"],
                [[f"{e['t_s']:.3f}", e["service"], e["kind"], e["text"][:80]] for e in notable],
                text_cols=(1, 2, 3),
            ),
        ]
    return "\n".join(parts)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# HTML

_CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;color:#222;margin:0;
background:#f6f7f9}
main{max-width:1180px;margin:0 auto;padding:18px 28px 40px;background:#fff}
h1{font-size:1.45em;margin:.3em 0 .1em}h2{font-size:1.15em;margin:1.5em 0 .4em;
border-bottom:1px solid #ddd;padding-bottom:.2em}
.sub{color:#555;margin:0 0 .8em}
.warn{background:#fff4e5;border:1px solid #f0a040;padding:.6em .9em;border-radius:4px;margin:.8em 0}
.ok{background:#eef7ee;border:1px solid #7fbf7f;padding:.6em .9em;border-radius:4px;margin:.8em 0}
table{border-collapse:collapse;font-size:.88em;margin:.3em 0 .8em}
th,td{border:1px solid #ddd;padding:3px 9px;text-align:right;vertical-align:top}
th{background:#f0f2f5}td:first-child,th:first-child{text-align:left}
td.txt,th.txt{text-align:left;max-width:640px;word-break:break-word}
.grid{display:flex;flex-wrap:wrap;gap:0 34px;align-items:flex-start}
figure{margin:.4em 0 1.2em}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.86em;color:#555;max-width:900px}
nav a{margin-right:.9em;font-size:.9em}
code{background:#f0f2f5;padding:0 3px}
footer{color:#777;font-size:.8em;margin-top:2em}
"""


def _html_table(head: list[str], rows: list[list[str]], text_cols: tuple = ()) -> str:
    e = html.escape
    out = ["<table>"]
    if head:
        ths = []
        for i, h in enumerate(head):
            cls = ' class="txt"' if i in text_cols else ""
            ths.append(f"<th{cls}>{e(h)}</th>")
        out.append("<tr>" + "".join(ths) + "</tr>")
    for r in rows:
        cells = []
        for i, c in enumerate(r):
            cls = ' class="txt"' if i in text_cols else ""
            cells.append(f"<td{cls}>{e(c)}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def render_html(run: RunLog, summary: dict | None = None) -> str:
    """The report as one self-contained HTML document (figures as base64 PNG, inline CSS)."""
    summary = summary if summary is not None else run.summary()
    e = html.escape
    rec, info = summary["recording"], summary["run"]
    name = info.get("name") or "unknown"
    noun = info.get("noun") or "scenario"
    created = run.report.metadata.get("tubempc.recording", {}).get("created_ns", "")
    when = ""
    if created.isdigit():
        when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(int(created) / 1e9))
    n_agents = len(summary["per_robot"])
    agents = run.spec.agents_text(n_agents) if run.described else f"{n_agents} agent(s)"
    body = [
        f"<h1>Run report — {e(noun)} '{e(name)}', {e(info['controller'])}"
        f"{', N = ' + str(info['horizon']) if info['horizon'] else ''}</h1>",
        f'<p class="sub">{e(Path(rec["path"]).name)} · {e(agents)} · '
        f"clock {e(str(info['clock'] or '–'))} · {rec['duration_s']:.1f} s recorded"
        f"{' · ' + when if when else ''}</p>",
    ]
    cov = summary.get("coverage") or {}
    if rec["complete"] and cov.get("vouches"):
        body.append(f'<div class="ok">Recording complete: {rec["messages"]} messages, every '
                    f"chunk intact; {e(cov['text'])}.</div>")  # fmt: skip
    elif rec["complete"]:
        body.append(f'<div class="warn"><b>The record does not hold the whole run.</b> The '
                    f"file is intact ({rec['messages']} messages), but it is "
                    f"{e(cov.get('text', 'incomplete'))}: the metrics are those of the steps "
                    "recorded.</div>")  # fmt: skip
    else:
        body.append(
            f'<div class="warn"><b>Incomplete recording.</b> Read {rec["messages"]} messages '
            f"({rec['duration_s']:.2f} s) up to the last complete chunk. {e(_loss_text(rec))}. "
            f"Stopped by: {e(rec['error'] or '–')}.</div>"
        )
    agreement = (summary.get("integrity") or {}).get("agreement") or {}
    if agreement.get("agrees") is False:
        body.append('<div class="warn"><b>The controller\'s errors and the plant\'s states '
                    f"disagree</b> ({e(agreement['text'])}): the same numbers in any run, so "
                    "states or commands were changed after they were recorded.</div>")
    sig = rec.get("signature") or {}
    if sig.get("status") == "tampered":
        body.append(f'<div class="warn"><b>The recording was changed after it was written.</b> '
                    f"Its signature does not verify: {e(sig['text'])}. Nothing in this report "
                    "can be trusted past that record.</div>")  # fmt: skip
    if summary.get("metrics") is None:
        body.append('<div class="warn">No run info in this recording: the scenario, hence the '
                    "metrics, reference and bounds, are unknown.</div>")  # fmt: skip
    figs = render_figures(run)
    nav = ['<a href="#summary">Summary</a>'] + [f'<a href="#fig-{s}">{e(t)}</a>'
                                                for s, t, _c, _p in figs]  # fmt: skip
    nav += ['<a href="#loop">Loop and compute</a>', '<a href="#messages">Messages</a>',
            '<a href="#events">Events</a>', '<a href="#recording">Recording</a>']  # fmt: skip
    body.append("<nav>" + "".join(nav) + "</nav>")
    body.append('<h2 id="summary">Summary</h2><div class="grid">')
    head, rows = _fleet_table(*_metric_rows(summary))
    if rows:
        body.append("<div><h3>Metrics</h3>" + _html_table(head, rows) + "</div>")
    body.append("<div><h3>Run</h3>" + _html_table([], _run_rows(summary)) + "</div></div>")
    for stem, title, caption, png in figs:
        data = base64.b64encode(png).decode("ascii")
        body.append(
            f'<h2 id="fig-{stem}">{e(title)}</h2><figure><img alt="{e(title)}" '
            f'src="data:image/png;base64,{data}"><figcaption>{e(caption)}</figcaption></figure>'
        )
    body.append('<h2 id="loop">Loop, compute time and steps</h2>')
    if summary["per_robot"]:
        head, rows = _fleet_table(*_robot_rows(summary))
        body.append(_html_table(head, rows, text_cols=tuple(range(1, len(head)))))
    body.append('<h2 id="messages">Messages per channel</h2>')
    body.append(_html_table(["channel", "messages"],
                            [[k, str(v)] for k, v in summary["channels"].items()]))  # fmt: skip
    body.append('<h2 id="events">Events</h2>')
    ev = summary["events"]["list"]
    body.append(
        _html_table(["t [s]", "service", "kind", "text"],
                    [[f"{x['t_s']:.3f}", x["service"], x["kind"], x["text"][:400]] for x in ev],
                    text_cols=(3,))
        if ev else "<p>No events recorded.</p>"
    )  # fmt: skip
    body.append('<h2 id="recording">Recording</h2>')
    body.append(_html_table([], _recording_rows(summary), text_cols=(1,)))
    body.append(
        "<footer>Generated by <code>tubempc report</code>. Loop latency: the plant's publication "
        "stamp of a state to the recorder's receive time of its command.</footer>"
    )
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>tubempc report — {e(name)}</title><style>{_CSS}</style></head>"
        "<body><main>\n" + "\n".join(body) + "\n</main></body></html>\n"
    )


def write_report(run: RunLog, path, summary: dict | None = None) -> Path:
    """Write :func:`render_html` to ``path`` (directories created); return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render_html(run, summary), encoding="utf-8")
    return path
