"""What round 36's screen scripts share: benchmarks/motion_judge.py as a module (`mj`, its `emit` for the rows), and the
start of the motion event on a trained run, as the scripts read it."""
import importlib.util
from pathlib import Path

from deeprig_lite import grouping, metrics, procedure

_spec = importlib.util.spec_from_file_location("motion_judge", str(Path(__file__).resolve().parents[3] / "benchmarks" / "motion_judge.py"))
mj = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mj)


def event_start(run):
    """`(rig, arrays, stack, bind, parts, tinv, m, lab0, inside, miou, row)` of a per-character run: its event samples
    (`motion_judge.event_samples`), the rig's start of the event (`grouping.rig_start`), its labels, the character's
    pixels, part mIoU of a labelling `(S, S)` or `(1, S, S)`, and a row naming the run with the rig's own mIoU."""
    rig, _, arrays, s, stack = mj.event_samples(run)
    bind, parts = stack[:1, 0], s["parts"][0]
    w, tinv = grouping.rig_start(rig.eval(), stack)
    m = w.shape[1]
    lab0 = procedure.labels(w)
    inside = grouping._inside(bind)[0]

    def miou(lab):
        return round(metrics.part_metrics(procedure.one_hot(lab.reshape(1, *lab.shape[-2:]), m)[0], parts)["part_miou"], 4)

    row = {"run": run, "paint": arrays["meta"]["params"].get("paint"), "rig": miou(lab0)}
    return rig, arrays, stack, bind, parts, tinv, m, lab0, inside, miou, row
