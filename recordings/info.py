"""``fleet info``: what a recording holds, in the manner of ``ros2 bag info``.

Duration in ticks and seconds, the robots, scenario and seed, the message count of every channel,
per directed link the packets offered and dropped with the effective drop rate (from
``relay/delivery``), the completeness rule, shield overrides per robot, and whether every robot arrived (from the run's
``fleet/summary`` when recorded, and independently from the robots' final states).
"""
from __future__ import annotations

from typing import Any

from recordings.model import NOT_SENT, Recording


def _arrived(rec: Recording) -> dict[int, bool]:
    """Each robot at its target after its last recorded step (heading too, when the target has one)."""
    final, targets = rec.final_cells(), rec.targets
    out = {}
    for i in rec.roster:
        if i not in final or i not in targets:
            out[i] = False
            continue
        (cell, heading), (tcell, theading) = final[i], targets[i]
        out[i] = cell == tcell and (theading is None or heading == theading)
    return out


def link_stats(rec: Recording) -> dict[str, dict[str, Any]]:
    """``"S:R"`` -> offered, delivered, dropped (lost, or late under ``strict``), late (delayed past
    the tick: lost under ``strict``, delivered at a later tick under ``reach``), duplicated,
    drop_rate; packets never sent (the sender withheld it or was halted) are counted as ``not_sent``."""
    links: dict[tuple[int, int], dict[str, Any]] = {}
    for rows in rec.deliveries.values():
        for s, r, copies, reason, _late in rows:
            st = links.setdefault((int(s), int(r)), {"offered": 0, "delivered": 0, "dropped": 0, "late": 0,
                                                     "duplicated": 0, "not_sent": 0})
            if reason in NOT_SENT and not copies:
                st["not_sent"] += 1
                continue
            st["offered"] += 1
            st["late"] += reason == "late"
            if copies == 0:
                st["dropped"] += 1
            else:
                st["delivered"] += 1
                st["duplicated"] += copies > 1
    out = {}
    for (s, r), st in sorted(links.items()):
        st["drop_rate"] = round(st["dropped"] / st["offered"], 4) if st["offered"] else 0.0
        out[f"{s}:{r}"] = st
    return out


def summarize(rec: Recording) -> dict[str, Any]:
    """The ``fleet info --json`` object."""
    c = rec.contents
    times = [m.log_time for m in c.messages]
    ticks = rec.ticks
    overrides = {str(i): 0 for i in rec.roster}
    dropouts = {str(i): 0 for i in rec.roster}
    events: dict[str, int] = {}
    for per in rec.decisions.values():
        for i, d in per.items():
            overrides[str(i)] = overrides.get(str(i), 0) + bool(d.overridden)
            dropouts[str(i)] = dropouts.get(str(i), 0) + bool(d.dropout)
            if d.event:
                events[d.event] = events.get(d.event, 0) + 1
    links = link_stats(rec)
    offered = sum(v["offered"] for v in links.values())
    dropped = sum(v["dropped"] for v in links.values())
    arrived = _arrived(rec)
    sim_times = [t.sim_time for t in (*rec.tick_messages.values(), *rec.poses.values()) if t.sim_time]
    meta = rec.meta
    return {
        "file": str(rec.path),
        "complete": c.complete,
        "truncated": "" if c.complete else c.stop_reason,
        "segments": [{"file": f, "complete": ok, "truncated": why} for f, ok, why in c.segments],
        "profile": c.header.profile if c.header else "",
        "library": c.header.library if c.header else "",
        "source": meta.get("source", ""),
        "scenario": meta.get("scenario", ""),
        "seed": meta.get("seed"),
        "shield": meta.get("shield", ""),
        "completeness": rec.completeness,
        "completeness_recorded": "completeness" in meta,
        "loss_model": meta.get("loss_model"),
        "robots": list(rec.roster),
        "ticks": len(ticks),
        "first_tick": ticks[0] if ticks else None,
        "last_tick": ticks[-1] if ticks else None,
        "duration_s": round((max(times) - min(times)) / 1e9, 6) if times else 0.0,
        "sim_time_s": round(max(sim_times), 6) if sim_times else None,
        "messages": len(c.messages),
        "chunks": c.chunks,
        "channels": dict(sorted(c.channel_counts().items())),
        "undecodable": rec.undecodable,
        "packets_sent": offered,
        "packets_dropped": dropped,
        "drop_rate": round(dropped / offered, 4) if offered else 0.0,
        "packets_late": sum(v["late"] for v in links.values()),
        "links": links,
        "shield_overrides": sum(overrides.values()),
        "shield_overrides_per_robot": overrides,
        "dropouts_per_robot": dropouts,
        "shield_events": dict(sorted(events.items())),
        "world_events": len(rec.events),
        "arrived": [arrived[i] for i in rec.roster],
        "all_arrived": bool(arrived) and all(arrived.values()),
        "summary": rec.summary,
        "attachments": [a.name for a in c.attachments],
    }


def format_info(s: dict[str, Any]) -> str:
    lines = [f"File:              {s['file']}{'' if s['complete'] else '  (TRUNCATED: ' + s['truncated'] + ')'}",
             *([f"Segments:          {len(s['segments'])} read as one (a restarted recorder): "
                + ", ".join(g["file"] + ("" if g["complete"] else " (cut short)") for g in s["segments"])]
               if len(s.get("segments", ())) > 1 else []),
             f"Recorded by:       {s['source']}   ({s['library']})",
             f"Scenario:          {s['scenario']}   shield {s['shield']}   seed {s['seed']}",
             f"Completeness:      {s['completeness']}"
             + ("" if s["completeness_recorded"] else "   (not recorded: a recording before the rule was; read as strict)"),
             f"Robots:            {len(s['robots'])} ({', '.join(f'MR{r}' for r in s['robots'])})",
             f"Duration:          {s['ticks']} ticks (ticks {s['first_tick']}..{s['last_tick']}), "
             f"{s['duration_s']:.3f} s recorded" + (f", {s['sim_time_s']:.3f} s simulated" if s['sim_time_s'] else ""),
             f"Messages:          {s['messages']} in {s['chunks']} chunks",
             "Channels:"]
    width = max((len(t) for t in s["channels"]), default=10)
    for topic, n in s["channels"].items():
        lines.append(f"  {topic:<{width}}  {n:7d} msgs")
    if s["undecodable"]:
        lines.append(f"Undecodable:       {s['undecodable']}")
    lines.append(f"Packets:           {s['packets_sent']} sent, {s['packets_dropped']} dropped "
                 f"(effective drop rate {s['drop_rate']:.3f})"
                 + (f", {s['packets_late']} late" if s["packets_late"] else ""))
    for link, st in s["links"].items():
        lines.append(f"  {link:>7}  sent {st['offered']:5d}  dropped {st['dropped']:5d}  rate {st['drop_rate']:.3f}"
                     + (f"  late {st['late']}" if st["late"] else "")
                     + (f"  duplicated {st['duplicated']}" if st["duplicated"] else ""))
    per = "  ".join(f"MR{k}: {v}" for k, v in s["shield_overrides_per_robot"].items())
    lines.append(f"Shield overrides:  {s['shield_overrides']}   ({per})")
    if s["shield_events"]:
        lines.append("Shield events:     " + "  ".join(f"{k}: {v}" for k, v in s["shield_events"].items()))
    arrived = "  ".join(f"MR{r}: {'yes' if a else 'no'}" for r, a in zip(s["robots"], s["arrived"]))
    lines.append(f"All arrived:       {'yes' if s['all_arrived'] else 'no'}   ({arrived})")
    if s["summary"] is not None:
        sm = s["summary"]
        lines.append(f"Run summary:       all_arrived={sm.get('all_arrived')} deadlock={sm.get('deadlock')} "
                     f"collisions={sm.get('collisions')} makespan={sm.get('makespan')}")
    if s["world_events"]:
        lines.append(f"World events:      {s['world_events']}")
    return "\n".join(lines)
