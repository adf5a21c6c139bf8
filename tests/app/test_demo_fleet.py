"""The demo fleet (app.demo): test-bench and mid-rise lifts, healthy and with a misaligned joint at one of
the lift's own rail joints, the test-bench ones first (so `--installations 4` is the bench fleet)."""

from app.demo import DEMO_FLEET
from liftcore.physics.params import preset
from liftcore.physics.rails import JointMisalignment, parse_fault


def test_the_fleet_has_healthy_and_faulty_lifts_of_both_presets():
    by_preset = {}
    for inst in DEMO_FLEET:
        by_preset.setdefault(inst.preset, []).append(inst)
    assert set(by_preset) == {"test-bench", "mid-rise"}
    for insts in by_preset.values():
        assert any(not i.faults for i in insts) and any(i.faults for i in insts)
    assert [i.preset for i in DEMO_FLEET[:4]] == ["test-bench"] * 4
    assert len({i.name for i in DEMO_FLEET}) == len(DEMO_FLEET)


def test_every_demo_fault_is_a_misaligned_joint_at_a_joint_of_its_lift():
    for inst in DEMO_FLEET:
        joints = preset(inst.preset).cabin_rails.joints
        for spec in inst.faults:
            fault = parse_fault(spec)
            assert isinstance(fault, JointMisalignment)
            assert min(abs(fault.height - h) for h in joints) < 1e-9, (inst.name, spec, joints)
