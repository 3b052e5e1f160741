"""Child process for the crash test: a 25 Hz real-time run writing samples until killed."""
import sys
import time

from app.scheduler import FixedRateScheduler
from controllers import published_controller_set
from controllers.loop import ClosedLoop
from controllers.plant import Plant
from controllers.references import TrackConfig, make_track
from controllers.runtime import make_controller
from study import storage as st
from study.protocol.config import StudyConfig
from study.protocol.service import create_study, enrol, load_study
from study.storage.writer import SampleWriter


def main(db: str) -> None:
    store = st.open_store(db)
    sid = create_study(store=store, config=StudyConfig(familiarisation_s=60, run_s=60))
    study = load_study(store=store, study_id=sid)
    subj = enrol(store=store, study=study, code="K1")
    study.protocol.consent(subj.id)
    study.protocol.instructions_done(subj.id)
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
