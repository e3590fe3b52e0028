"""A failure inside the image pipeline stops the instrument with the cause; it never silently ends acquisition."""

from __future__ import annotations

from engine.events import EventKind
from engine.instrument_state import InstrumentState
from engine.trajectory import parse_plan
from fake_devices import fake_engine


def test_an_exception_in_the_pipeline_faults_the_engine_and_holds_motion():
    rig = fake_engine()  # the pipeline's failure is the point: the devices only have to deliver frames
    rig.bring_to_ready()
    rig.calibrate()
    engine = rig.engine
    decision, record = engine.start_scan(parse_plan({"pattern": "spiral", "diameter_um": 300.0}))
    assert decision.accepted
    engine.run_until(lambda: record.status.value == "running" and len(record.estimates) > 10, 5.0)
    mosaicker = engine._acquisition.mosaicker

    def broken_add(*args, **kwargs):
        raise MemoryError("no room for the frame")

    mosaicker.add = broken_add
    engine.advance(0.1)
    assert engine.state.current is InstrumentState.fault
    causes = [e.details["cause"] for e in engine.events.events(kinds=[EventKind.fault])]
    assert any("image pipeline: no room for the frame" in cause for cause in causes)
    held = engine.commanded_um
    engine.advance(0.2)
    assert (engine.commanded_um == held).all()
    assert record.status.value == "faulted" and record.mosaic.bounds_um() is not None
