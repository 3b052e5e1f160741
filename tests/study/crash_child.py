"""Child process for the crash test: a 25 Hz real-time run writing samples until killed."""
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))   # the checkout: tests.studies

from app.scheduler import FixedRateScheduler
from controllers import published_controller_set
from controllers.loop import ClosedLoop
from controllers.plant import Plant
from controllers.references import TrackConfig, make_track
from controllers.runtime import make_controller
from study import storage as st
from study.storage.writer import SampleWriter
from tests.studies import subject_ready_to_drive


def main(db: str) -> None:
    store = st.open_store(db)
    study, subj = subject_ready_to_drive(store, code="K1", familiarisation_s=60, run_s=60)
    run, _ = study.protocol.start_run(subj.id)
    writer = SampleWriter(db, flush_interval=0.5)
    track = make_track(TrackConfig(kind="step", duration=60))
    loop = ClosedLoop(track, make_controller("NC", published_controller_set()), Plant.make())
    sched = FixedRateScheduler(0.04)
    sched.start()
    print(f"START {time.time():.6f} {run.id}", flush=True)
    while not loop.done:
        info = sched.wait()
        row = loop.tick((0.3, 0.0), lateness=info.lateness)
        writer.submit(run.id, row[None, :])


if __name__ == "__main__":
    main(sys.argv[1])
