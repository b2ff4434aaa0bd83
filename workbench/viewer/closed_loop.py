"""Closed loop panel: start a closed-loop probe (a policy's campaign run twice on the same start
states, as a control arm and as an intervention arm whose observations are edited online), resume
an unfinished one, and read any probe of this server (started here, through POST /api/closed-loop,
or found under the recordings root): both arms' outcomes per start state and per split, the
success difference with its paired 95% interval (Newcombe) and McNemar's p. Read from the arms'
results files, so a running probe shows the pairs finished so far (engine:
``stereopatch.evaluation.paired``; docs/evaluation.md, "Closed-loop probes")."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import SessionError
from .panel import NONE, Panel, md_table, options

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState

HINT = ("No closed-loop probe yet: start one above (or with `POST /api/closed-loop`; `workbench "
        "closed-loop-probe` writes its own summary JSON, which this tab does not list).")
START = "Start closed-loop probe"
RESUME = "Resume this probe"
PROBE = "Closed-loop probe"
CELLS = "Patch set R0,C0,R1,C1"
N_STEPS = "Actions per inference"
TASKS = ("stack_extract", "pick_place")
POLL_S = 1.0


def _root(session: Any) -> Path:
    from stereopatch.evaluation.paired import PROBES_FOLDER

    return Path(session.recordings_path()) / PROBES_FOLDER


def _folders(session: Any) -> list[Path]:
    from stereopatch.evaluation.paired import list_probes

    return list_probes(_root(session))


def policy_path(session: Any, name: str) -> str:
    """The checkpoint folder of a loaded policy (``expert`` as is); a served policy is refused."""
    from stereopatch.evaluation.paired import ProbeError

    if name == "expert":
        return "expert"
    entry = session.policy_entry(name)
    if getattr(entry, "remote", None):
        raise ProbeError(f"policy {name!r} is served remotely: closed-loop probes run checkpoint folders")
    return str(entry.path)


def reuse_steps(value: Any) -> int | None:
    """The tab's *Actions per inference* as the probe's ``n_action_steps``: 0 or empty is None (the
    policy's own execution); anything but a whole number is a ProbeError naming the input."""
    from stereopatch.evaluation.paired import ProbeError

    if value is None or not str(value).strip():
        return None
    try:
        number = float(value)  # (not ``v``: panels call their viewer context ``v``)
    except ValueError:
        raise ProbeError(f"{N_STEPS} must be a whole number (0: the policy's own execution), got {value!r}") from None
    if not number.is_integer():
        raise ProbeError(f"{N_STEPS} must be a whole number (0: the policy's own execution), got {value!r}")
    return int(number) or None


def probe_picture(summary: dict[str, Any], width: int = 640) -> np.ndarray:
    """Per split: both arms' success rates (bars, Wilson 95% intervals) and the difference with its
    Newcombe interval on a -100..+100 pp axis (0 marked)."""
    import cv2

    from stereopatch.evaluation.report import wilson_interval

    splits = [(k, v) for k, v in summary["splits"].items() if v["pairs"]]
    row = 70
    pic = np.full((max(1, len(splits)) * row + 30, width, 3), 255, np.uint8)
    left, mid = 90, width // 2
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(pic, "success rate (0..100 %)", (left, 18), font, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(pic, "difference, pp (-100..+100)", (mid + 20, 18), font, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    bar_w = mid - left - 20
    d_lo, d_hi = mid + 20, width - 20
    for r, (name, st) in enumerate(splits):
        y = 30 + r * row
        cv2.putText(pic, name, (8, y + 30), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        for j, (arm, k, colour) in enumerate((("control", st["control_successes"], (90, 90, 90)),
                                              ("intervention", st["intervention_successes"], (40, 110, 220)))):
            n = st["pairs"]
            yy = y + 8 + j * 26
            cv2.rectangle(pic, (left, yy), (left + int(bar_w * k / n), yy + 16), colour, -1)
            lo, hi = wilson_interval(k, n)
            cv2.line(pic, (left + int(bar_w * lo), yy + 8), (left + int(bar_w * hi), yy + 8), (0, 0, 0), 1)
            cv2.putText(pic, f"{arm} {k}/{n}", (left + 4, yy + 13), font, 0.4, (255, 255, 255) if k else (0, 0, 0),
                        1, cv2.LINE_AA)

        def x(pp: float) -> int:
            return int(d_lo + (pp + 1.0) / 2.0 * (d_hi - d_lo))

        yc = y + 30
        cv2.line(pic, (d_lo, yc), (d_hi, yc), (200, 200, 200), 1)
        cv2.line(pic, (x(0.0), yc - 14), (x(0.0), yc + 14), (120, 120, 120), 1)
        lo, hi = st["difference_ci95"]
        cv2.line(pic, (x(lo), yc), (x(hi), yc), (200, 40, 40), 3)
        cv2.circle(pic, (x(st["difference"]), yc), 5, (200, 40, 40), -1)
        cv2.putText(pic, f"{100 * st['difference']:+.0f} [{100 * lo:+.0f}, {100 * hi:+.0f}]  p={st['mcnemar_p']:.2g}",
                    (d_lo, yc + 26), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return pic


def probe_markdown(d: dict[str, Any]) -> str:
    """The settings, the per-split table and the pairs of one probe (``paired.read_probe``)."""
    st = d.get("settings") or {}
    iv = st.get("intervention") or {}
    head = (f"**{Path(str(st.get('policy', '?'))).name}** on {st.get('task', '?')}, intervention "
            f"**{iv.get('kind', '?')}**" + (f" cells {iv['cells']}" if iv.get("cells") else "") +
            f"; {st.get('episodes', '?')} start states from seed {st.get('seed', '?')}; " +
            (f"{st['n_action_steps']} actions per inference; " if st.get("n_action_steps") else "") +
            f"state {d.get('state')}; done control {d.get('done', {}).get('control', 0)}, "
            f"intervention {d.get('done', {}).get('intervention', 0)}")
    if d.get("error"):
        return head + f"\n\n**error:** {d['error']}"
    s = d.get("summary")
    if not s:
        return head + "\n\nNo finished pair yet."
    rows = [[name, f"{v['control_successes']}/{v['pairs']}", f"{v['intervention_successes']}/{v['pairs']}",
             f"{100 * v['difference']:+.1f}", f"[{100 * v['difference_ci95'][0]:+.1f}, {100 * v['difference_ci95'][1]:+.1f}]",
             v["mcnemar_p"], f"{v['table']['control_only']} / {v['table']['intervention_only']}"]
            for name, v in s["splits"].items() if v["pairs"]]
    table = md_table(["split", "control", "intervention", "difference (pp)", "95% interval (Newcombe)",
                      "McNemar p", "discordant (ctl only / int only)"], rows)
    ok = {True: "success", False: "failure"}
    pairs = md_table(["episode", "seed", "split", "control", "intervention"],
                     [[p["index"], p["seed"], p["split"] or "—",
                       ok[p["control"]] + (f" ({p['control_failure']})" if p["control_failure"] else ""),
                       ok[p["intervention"]] + (f" ({p['intervention_failure']})" if p["intervention_failure"] else "")]
                      for p in s["pairs"]])
    return f"{head}\n\n{table}\n\n{pairs}"


class ClosedLoopPanel(Panel):
    parts = frozenset()

    def __init__(self, v: "PanelContext"):
        from stereopatch.evaluation.paired import INTERVENTIONS, MODALITIES

        gui = v.gui
        self.v = v
        self._polling = threading.Lock()
        names = ["expert"] + [n for n in v.session.loadable_policy_names() if n != "expert"]
        self.policy = gui.add_dropdown("Probe policy", names, initial_value=names[0])
        self.task = gui.add_dropdown("Probe task", list(TASKS), initial_value=TASKS[0])
        self.kind = gui.add_dropdown("Intervention", list(INTERVENTIONS), initial_value="occlude")
        self.cells = gui.add_text(CELLS, "1,4,8,15")
        self.modality = gui.add_dropdown("Occlude fills", list(MODALITIES), initial_value="depth")
        self.h_mm = gui.add_number("Depth edit (mm)", 30.0, min=-500.0, max=500.0, step=1.0)
        self.episodes = gui.add_number("Start states", 4, min=1, max=200, step=1)
        self.seed = gui.add_number("First seed", 100000, min=0, max=2**31 - 1, step=1)
        self.n_steps = gui.add_number(N_STEPS, 0, min=0, step=1)
        self.start = gui.add_button(START)
        self.status = gui.add_markdown(
            "Both arms share the reset seeds (start state i: first seed + i). Patch set: inclusive cells of the "
            "policy's patch grid (the expert's: 10x20); empty edits the target's region (depth edit) or swaps "
            "the whole depth map (depth swap). Actions per inference: N reuses each predicted chunk for N steps in "
            "both arms (1..the policy's chunk length); 0 or empty runs the policy's own execution. The probe "
            "runs in the background, one at a time per server.")
        self.probe = gui.add_dropdown(PROBE, [NONE])
        self.refresh = gui.add_button("Refresh")
        self.resume = gui.add_button(RESUME, disabled=True)
        self.chart = v.pictures.add(gui, label="Both arms and the paired difference", format="png")
        self.text = gui.add_markdown(HINT)

        def later(fn: Any) -> Any:
            return lambda _: threading.Thread(target=fn, daemon=True, name="closed-loop-panel").start()

        self.probe.on_update(later(self.show))
        self.refresh.on_click(later(self.reload))
        self.start.on_click(later(self.start_probe))
        self.resume.on_click(later(self.resume_probe))
        threading.Thread(target=self.reload, daemon=True, name="closed-loop-panel").start()

    def start_probe(self) -> None:
        from stereopatch.evaluation.paired import ProbeError, build_paired, start_probe

        cells = str(self.cells.value).strip() or None
        try:
            paired = build_paired(policy_path(self.v.session, str(self.policy.value)), str(self.task.value),
                                  str(self.kind.value), int(self.episodes.value), int(self.seed.value), cells=cells,
                                  modality=str(self.modality.value), h_mm=float(self.h_mm.value),
                                  n_action_steps=reuse_steps(self.n_steps.value))
            job = start_probe(_root(self.v.session), paired)
        except (ProbeError, SessionError) as e:  # the engine names the command line's flag: name the input
            self.status.content = f"**cannot start the probe:** {str(e).replace('--n-action-steps', N_STEPS)}"
            return
        n = paired.n_action_steps
        self.status.content = (f"started probe **{job.folder.name}** ({paired.intervention.text()}"
                               + (f"; {n} actions per inference" if n else "") + ")")
        self.reload(select=job.folder.name)
        self._poll()

    def resume_probe(self) -> None:
        from stereopatch.evaluation.paired import ProbeError, resume_probe

        name = self.probe.value
        try:
            job = resume_probe(_root(self.v.session) / name)
        except ProbeError as e:
            self.status.content = f"**cannot resume {name}:** {e}"
            return
        self.status.content = f"resumed probe **{job.folder.name}**: running only the episodes it lacks"
        self.show()
        self._poll()

    def _poll(self) -> None:
        """Redraw the selected probe every POLL_S seconds while it runs (one poller per panel)."""
        if not self._polling.acquire(blocking=False):
            return
        try:
            while not self.v.closed and self.show() == "running":
                time.sleep(POLL_S)
        finally:
            self._polling.release()

    def reload(self, select: str | None = None) -> None:
        names = [f.name for f in _folders(self.v.session)]
        keep = select if select in names else self.probe.value if self.probe.value in names else \
            (names[0] if names else NONE)
        self.probe.options = options(names)
        self.probe.value = keep
        self.show()

    def show(self) -> str | None:
        """Draw the selected probe; returns its state (None when none is selected)."""
        from stereopatch.evaluation.paired import probe_progress

        name = self.probe.value
        if name == NONE:
            self.text.content = HINT
            self.resume.disabled = True
            return None
        try:
            d = probe_progress(_root(self.v.session) / name)
        except Exception as e:  # noqa: BLE001 - a damaged file is shown, not raised
            self.text.content = f"**cannot read probe {name}:** {e}"
            return "error"
        self.resume.disabled = d.get("state") not in ("unfinished", "error")
        self.text.content = probe_markdown(d)
        if d.get("summary"):
            summary = d["summary"]
            self.v.pictures.show(self.chart, lambda: probe_picture(summary))
        return d.get("state")

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        pass
