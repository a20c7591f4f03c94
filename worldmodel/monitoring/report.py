"""alarms.json, the monitor's report: the checkpoint, the threshold and what it rests on, every run's summary as it
stands (the file rewritten atomically after every change, so that a followed run's report is current), and at the
end the runs judged by their recorded faults (:mod:`.outcomes`)."""

from __future__ import annotations

from pathlib import Path

from plants.files import write_json
from worldmodel.outputs import writing

from .outcomes import summarise_episodes
from .score import Calibration


class AlarmsReport:
    """The report of one ``worldmodel monitor`` call, written to ``path``."""

    def __init__(self, path: Path, ckpt: Path, state: dict, cal: Calibration, versions: dict):
        self.path = Path(path)
        rests_on = {} if cal.false_alarms is None else cal.false_alarms.to_dict()
        self.data = {"checkpoint": str(ckpt), "checkpoint_step": int(state.get("step", -1)),
                     "threshold": cal.threshold, "config": cal.config.to_dict(),
                     "calibration": {"runs": cal.runs, "steps": cal.steps, "achieved_rate": cal.achieved_rate,
                                     "false_alarms": rests_on},
                     "versions": versions, "runs": []}

    def save(self, summaries: list[dict]) -> None:
        """The runs' summaries so far (``RunMonitor.summary``), written with the rest (``runs.monitor_runs``'s
        ``save``); a full disk is one line (``outputs.writing``)."""
        self.data["runs"] = list(summaries)
        with writing(self.path):
            write_json(self.path, self.data)

    def finish(self, judged: list[dict]) -> dict:
        """Add the runs judged by their faults (``outcomes.judge_run`` of each) and their figures of merit
        (``outcomes.summarise_episodes``) as "scoring", write it, and return the report."""
        self.data["scoring"] = {**summarise_episodes(judged), "runs": judged}
        self.save(self.data["runs"])
        return self.data

    def rerun_properties(self) -> dict:
        """What the Rerun recording of the alarms carries about the call."""
        return {"command": "monitor", "checkpoint": self.data["checkpoint"], "threshold": self.data["threshold"],
                "config": self.data["config"], "versions": self.data["versions"]}
