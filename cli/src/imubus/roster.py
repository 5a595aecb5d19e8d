"""Who is on the bus, for `imubus ls` (pure, no I/O): liveliness tokens and status reports, one row per service.

Liveliness decides whether a service is there: a service whose token was withdrawn is `gone` at
once, whatever its last status said; only a clean exit's final report says `stopped`. A report
of `running` from a service that never declared a token is not trusted either (`no token`).
"""

import math
from dataclasses import dataclass

COLUMNS = ("DEVICE", "SERVICE", "STATE", "UPTIME", "RATE", "DROPS", "LATENCY p50/p99", "SIGNED", "PID")


@dataclass
class Entry:
    """One service of one device: its token and its latest status report (times in s, monotonic)."""

    device: str
    service: str
    token: bool = False  # its liveliness token is declared now
    token_seen: bool = False
    gone_at: float | None = None  # when its token was withdrawn
    report: dict | None = None
    report_at: float | None = None


def _number(value) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) \
        and math.isfinite(value) else None


def _dict(value) -> dict:
    return value if isinstance(value, dict) else {}


class Roster:
    """The services seen so far; feed it token changes and status reports, read rows()."""

    def __init__(self):
        self.entries: dict[tuple[str, str], Entry] = {}

    def _entry(self, device: str, service: str) -> Entry:
        return self.entries.setdefault((device, service), Entry(device, service))

    def token(self, device: str, service: str, present: bool, now: float) -> None:
        """A liveliness token imu/<device>/alive/<service> was declared (present) or withdrawn."""
        e = self._entry(device, service)
        e.token = present
        e.token_seen |= present
        e.gone_at = None if present else now

    def status(self, device: str, service: str, report, now: float) -> None:
        """A status report on imu/<device>/status/<service> (the key names it, not the report's fields)."""
        e = self._entry(device, service)
        e.report, e.report_at = (report if isinstance(report, dict) else {}), now

    def state(self, e: Entry) -> str:
        """running, starting, stopped, gone, no token (a report but never a token), alive (a token, no report yet)."""
        said = str(_dict(e.report).get("state", "")) or None
        if e.token:
            return said if said in ("starting", "running") else "alive"
        if said == "stopped":
            return "stopped"
        if e.token_seen:
            return "gone"
        return "starting" if said == "starting" else "no token"

    def pending(self) -> bool:
        """A service is known by its token only, its first status report not yet in."""
        return any(e.token and e.report is None for e in self.entries.values())

    def rows(self, now: float) -> list[dict]:
        """One dict per service, by device then service: the table's cells and the figures behind them."""
        return [self._row(self.entries[k], now) for k in sorted(self.entries)]

    def _row(self, e: Entry, now: float) -> dict:
        state = self.state(e)
        r = _dict(e.report)
        live = state in ("running", "starting", "alive")
        counters, rates = _dict(r.get("counters")), _dict(r.get("rates_hz"))
        row = {"device": e.device, "service": e.service, "state": state, "pid": r.get("pid"),
               "signed": "signature" in r if e.report is not None else None}
        uptime = _number(r.get("uptime_s"))
        row["uptime_s"] = uptime + (now - e.report_at) if live and uptime is not None else None
        if e.gone_at is not None and state == "gone":
            row["gone_s"] = now - e.gone_at
        work = {k: _number(v) for k, v in rates.items() if not str(k).startswith("dropped_") and _number(v)}
        if live and work:
            name = max(work, key=work.get)
            row["rate"] = (name, work[name])
        row["drops"] = sum(_number(v) or 0 for k, v in counters.items() if str(k).startswith("dropped_"))
        row["drop_rate"] = sum(_number(v) or 0 for k, v in rates.items() if str(k).startswith("dropped_"))
        latency = _dict(r.get("latency_ms"))
        if live and _number(latency.get("p50")) is not None and _number(latency.get("p99")) is not None:
            row["latency_ms"] = (_number(latency["p50"]), _number(latency["p99"]))
        return row


def cells(row: dict) -> tuple[str, ...]:
    """The table cells of one row, in COLUMNS order."""
    state = row["state"] + (f" {row['gone_s']:.1f} s ago" if "gone_s" in row else "")
    uptime = f"{row['uptime_s']:.1f} s" if row.get("uptime_s") is not None else "-"
    rate = f"{row['rate'][1]:g}/s {row['rate'][0]}" if "rate" in row else "-"
    drops = f"{row['drops']:g}" + (f" ({row['drop_rate']:g}/s)" if row["state"] == "running" and row["drop_rate"]
                                   else "")
    latency = "{:.2f}/{:.2f} ms".format(*row["latency_ms"]) if "latency_ms" in row else "-"
    signed = {True: "yes", False: "no", None: "-"}[row["signed"]]
    pid = str(row["pid"]) if isinstance(row.get("pid"), int) else "-"
    return (row["device"], row["service"], state, uptime, rate, drops, latency, signed, pid)


def table(rows: list[dict]) -> str:
    """The rows as aligned columns under a header line."""
    lines = [COLUMNS] + [cells(r) for r in rows]
    widths = [max(len(line[i]) for line in lines) for i in range(len(COLUMNS))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(line, widths)).rstrip() for line in lines)


def headline(rows: list[dict]) -> str:
    """One line: how many services on how many devices, how many gone."""
    devices = {r["device"] for r in rows}
    gone = sum(r["state"] == "gone" for r in rows)
    return (f"{len(rows)} service{'s' if len(rows) != 1 else ''} on {len(devices)} "
            f"device{'s' if len(devices) != 1 else ''}" + (f", {gone} gone" if gone else ""))
