"""The core benchmark's result as a markdown table (``tubempc bench``)."""

from __future__ import annotations


def _fmt(v, unit: str = "", digits: int = 3) -> str:
    if isinstance(v, str):
        return v
    if v is None:
        return "-"
    return f"{v:.{digits}g}{unit}"


def _peer(result: dict, key: str, N: str):
    """A per-horizon peer figure, or why there is none."""
    if isinstance(result.get("peer_ms"), str):
        return result["peer_ms"]
    v = result.get(key, {}).get(N)
    v = v if v is not None else result.get("peer_ms", {}).get(N)
    return "failed" if isinstance(v, str) and v.startswith("failed") else v  # (JSON: why)


def format_table(result: dict) -> str:
    """The benchmark as a plain-text table for people."""
    hs = [str(N) for N in result["horizons"]]
    cols = [
        ("N", lambda k: k),
        ("step med ms", lambda k: _fmt(result["online_step_ms"][k]["median"])),
        ("step p99 ms", lambda k: _fmt(result["online_step_ms"][k]["p99"])),
        ("QP ms", lambda k: _fmt(result["online_qp_ms"][k]["median"])),
        ("tube ms", lambda k: _fmt(result["tube_ms"][k])),
        ("polytope ms", lambda k: _fmt(result["polytope_ms"].get(k))),
        ("×poly", lambda k: _fmt(result["tube_ratio_vs_polytope"].get(k), "×")),
        ("hull ms", lambda k: _fmt(result["hull_ms"][k])),
        ("×hull", lambda k: _fmt(result["tube_ratio_vs_hull"][k], "×")),
        ("×ampyc", lambda k: _fmt(_peer(result, "tube_ratio_vs_peer", k), "×")),
        ("cond/sparse", lambda k: _fmt(result["qp_condensed_vs_sparse"].get(k), "×")),
        ("osqp/piqp", lambda k: _fmt(result["qp_osqp_vs_piqp"].get(k), "×")),
        ("clarabel/piqp", lambda k: _fmt(result["qp_clarabel_vs_piqp"].get(k), "×")),
    ]
    rows = [[name for name, _ in cols]] + [[f(k) for _, f in cols] for k in hs]
    widths = [max(len(r[i]) for r in rows) for i in range(len(cols))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    d = result["design_ms"]
    m = result["machine"]
    fleet = result.get("fleet_step_us", {})
    lines += [
        "",
        "fleet step, µs per robot (one by one → one batch, ×):",
        *(
            f"  N={N}: "
            + ", ".join(
                f"M={M}: {_fmt(v['single_us'])} → {_fmt(v['batch_us'])} ({_fmt(v['ratio'])}×)"
                for M, v in by_m.items()
            )
            for N, by_m in fleet.items()
        ),
        f"offline design: LMI (18) {_fmt(d['lmi'])} ms, Omega (25) {_fmt(d['omega'])} ms",
        "QP max |Δg| vs PIQP sparse: "
        + ", ".join(
            f"N={k}: {max(result['qp_max_diff'][k].values()):.1e}"
            for k in hs
            if k in result["qp_max_diff"]
        ),
        f"machine: {m.get('cpu')}, {m.get('cores')} cores, Python {m.get('python')}, "
        f"numpy {m.get('numpy')}, PIQP {m.get('piqp')}",
        f"(quick={result['quick']}, {result['wall_s']:.0f} s; ratios are other/ours, same run)",
    ]
    return "\n".join(lines)
