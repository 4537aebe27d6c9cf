"""The C core (firmware/everyday_arm/protocol.c) on the host through ctypes: acknowledgements,
clamping, limits, slew, hold and relax timing with an injected clock, PCA9685 counts against the
datasheet formula, resynchronisation after garbage.  Expected values are written out by hand or
computed here in plain Python, never read back from the core."""

import struct
from fractions import Fraction

import pytest

from deploy import protocol as hp

WIDE = [hp.ChannelLimit(500, 2500, 25)] * 7


def send(core, type_, payload=b"", seq=1, now=None, corrupt=False):
    frame = hp.encode_frame(type_, seq, payload)
    if corrupt:  # flip one CRC bit, re-encode so the COBS layer stays valid
        raw = bytearray(hp.cobs_decode(frame[:-1]))
        raw[-1] ^= 0x01
        frame = hp.cobs_encode(bytes(raw)) + b"\x00"
    return hp.FrameDecoder().feed(core.feed(frame, now))


def ack(core, type_, payload=b"", seq=1, now=None):
    (reply,) = send(core, type_, payload, seq, now)
    assert (reply.type, reply.seq) == (0x80 | type_, seq)
    return reply.payload[0], reply.payload[1:]


def targets(*us):
    return struct.pack("<7H", *us)


def energize(core, us, now=0):
    ack(core, hp.Msg.SET_LIMITS, hp.pack_limits(WIDE), now=now)
    status, _ = ack(core, hp.Msg.SET_TARGETS, targets(*us), now=now)
    assert status == hp.Status.OK
    core.run(now + 20)  # first tick: the first target since boot is applied as is
    assert core.outputs == list(us)


def ref_counts(us, osc=25_000_000, prescale=121):
    x = Fraction(us * osc, (prescale + 1) * 1_000_000)
    return int(x + Fraction(1, 2))  # round half up


def test_boot_is_relaxed_and_announces_itself(make_core):
    core = make_core(5)
    assert core.outputs == [0] * 7 and core.mode() == hp.Mode.RELAXED
    assert core.update(5)  # the first update writes the all-off frame at once
    frame = core.pca_frame()
    assert frame[0] == 0x06 and len(frame) == 29
    assert all(frame[1 + 4 * ch:5 + 4 * ch] == b"\x00\x00\x00\x10" for ch in range(7))
    core.s.reset_cause = 0x08
    core.lib.evla_announce_boot(core.p)
    assert hp.FrameDecoder().feed(core.take_tx()) == [hp.Frame(0xFF, 0, bytes([1, 0x08]))]


def test_ping_reports_protocol_version_and_timing(make_core):
    status, data = ack(make_core(), hp.Msg.PING, seq=200)
    assert status == hp.Status.OK
    assert data == bytes([1, 7, 20]) + struct.pack("<HH", 200, 2000)


@pytest.mark.parametrize("type_,payload,status", [
    (hp.Msg.SET_TARGETS, targets(*[1500] * 7), hp.Status.OK),
    (hp.Msg.PING, b"", hp.Status.OK),
    (hp.Msg.RELAX, b"", hp.Status.OK),
    (hp.Msg.RELAX, b"\x40", hp.Status.OK),
    (hp.Msg.STATUS, b"", hp.Status.OK),
    (hp.Msg.SET_LIMITS, hp.pack_limits(WIDE), hp.Status.OK),
    (hp.Msg.SET_OSC, struct.pack("<I", 25_000_000), hp.Status.OK),
    (0x33, b"", hp.Status.UNKNOWN_TYPE),
    (0x7F, b"\x01\x02", hp.Status.UNKNOWN_TYPE),
])
def test_every_message_is_acknowledged(make_core, type_, payload, status):
    for seq in (0, 1, 255):
        assert ack(make_core(), type_, payload, seq=seq)[0] == status


@pytest.mark.parametrize("type_,bad_lengths", [
    (1, [0, 13, 15, 28]), (2, [1, 14]), (3, [2, 14]), (4, [1]), (5, [0, 14, 41, 43]), (6, [0, 3, 5])])
def test_wrong_payload_length_is_refused(make_core, type_, bad_lengths):
    core = make_core()
    for n in bad_lengths:
        assert ack(core, type_, bytes([0x22]) * n)[0] == hp.Status.BAD_LENGTH
    assert core.outputs == [0] * 7 and core.targets == [0] * 7 and list(core.s.max_us) == [2000] * 7


def test_crc_error_is_acknowledged_and_changes_nothing(make_core):
    core = make_core()
    energize(core, [1500] * 7)
    (reply,) = send(core, hp.Msg.SET_TARGETS, targets(*[1900] * 7), seq=9, now=100, corrupt=True)
    assert (reply.type, reply.seq, reply.payload) == (0x81, 9, bytes([hp.Status.CRC_ERROR]))
    assert core.targets == [1500] * 7 and core.s.crc_errors == 1
    core.run(210)  # a corrupted frame is no sign of life: the hold still comes at 200 ms
    assert core.mode() == hp.Mode.HOLDING


def test_acknowledgement_types_are_never_answered(make_core):
    core = make_core()
    assert send(core, 0x81, b"\x00\x00") == [] and send(core, 0xFF, b"\x01\x00") == []
    assert core.s.dropped == 2


def test_targets_are_clamped_to_the_limits(make_core):
    core = make_core()  # boot limits are 1000..2000 us on every channel
    status, data = ack(core, hp.Msg.SET_TARGETS, targets(500, 2500, 1500, 999, 2001, 1000, 0))
    assert status == hp.Status.CLAMPED and data == bytes([0b0011011])
    assert core.targets == [1000, 2000, 1500, 1000, 2000, 1000, 0]
    core.run(20)
    assert core.outputs == [1000, 2000, 1500, 1000, 2000, 1000, 0]


@pytest.mark.parametrize("bad", [(900, 800, 10), (300, 2000, 10), (500, 2800, 10), (500, 2500, 0)])
def test_bad_limits_are_refused_whole(make_core, bad):
    core = make_core()
    limits = WIDE[:3] + [hp.ChannelLimit(*bad)] + WIDE[4:]
    payload = b"".join(struct.pack("<3H", l.min_us, l.max_us, l.slew_us) for l in limits)
    status, data = ack(core, hp.Msg.SET_LIMITS, payload)
    assert status == hp.Status.BAD_VALUE and data == bytes([3])
    assert list(core.s.min_us) == [1000] * 7 and list(core.s.max_us) == [2000] * 7


def test_narrower_limits_clamp_targets_at_once_and_outputs_under_the_slew_limit(make_core):
    core = make_core()
    energize(core, [1900, 1500, 1500, 1500, 1500, 1500, 600])
    narrow = [hp.ChannelLimit(1000, 1800, 25)] + WIDE[1:6] + [hp.ChannelLimit(700, 2000, 25)]
    status, data = ack(core, hp.Msg.SET_LIMITS, hp.pack_limits(narrow), now=20)
    assert status == hp.Status.CLAMPED and data == bytes([0b1000001])
    assert core.targets[0] == 1800 and core.targets[6] == 700
    seen = []
    for t in range(21, 140):
        core.run(t)
        if core.outputs != (seen[-1] if seen else None):
            seen.append(core.outputs)
    # 100 us to go at 25 us a tick: 4 ticks (40, 60, 80, 100), not one jump
    assert [o[0] for o in seen] == [1900, 1875, 1850, 1825, 1800]
    assert [o[6] for o in seen] == [600, 625, 650, 675, 700]


def test_narrowing_2400_to_1200_takes_one_slew_step_a_tick(make_core):
    core = make_core()
    energize(core, [2400] * 7)
    ack(core, hp.Msg.SET_LIMITS, hp.pack_limits([hp.ChannelLimit(500, 1200, 25)] * 7), now=20)
    outs = []
    for t in range(40, 40 + 20 * 50, 20):  # a keep-alive every tick, so no hold comes in between
        ack(core, hp.Msg.PING, now=t - 1)
        core.run(t)
        outs.append(core.outputs[0])
    expected = [max(2400 - 25 * k, 1200) for k in range(1, 51)]  # (2400 - 1200) / 25 = 48 ticks
    assert outs == expected and core.outputs == [1200] * 7


def test_a_hold_while_slewing_into_narrowed_limits_stops_at_their_edge(make_core):
    core = make_core()
    energize(core, [2400] * 7)
    ack(core, hp.Msg.SET_LIMITS, hp.pack_limits([hp.ChannelLimit(500, 1200, 25)] * 7), now=20)
    core.run(220)  # the last valid frame was at 20: hold, with outputs still above 1200
    assert core.mode() == hp.Mode.HOLDING and core.outputs[0] == 2400 - 25 * 10
    assert core.targets == [1200] * 7  # not frozen outside the limits the host asked for
    core.run(1400)
    assert core.outputs == [1200] * 7


def test_re_energising_after_narrowing_slews_from_the_last_pulse(make_core):
    core = make_core()
    energize(core, [2400] * 7)
    ack(core, hp.Msg.RELAX, now=21)
    assert core.outputs == [0] * 7
    ack(core, hp.Msg.SET_LIMITS, hp.pack_limits([hp.ChannelLimit(500, 1200, 25)] * 7), now=22)
    ack(core, hp.Msg.SET_TARGETS, targets(*[1100] * 7), now=23)
    core.run(40)
    assert core.outputs == [2375] * 7  # one step from where the servo was left, not a jump


@pytest.mark.parametrize("type_,payload", [
    (0x33, b""),  # unknown type
    (0x7F, b"\x01\x02"),
    (hp.Msg.SET_TARGETS, targets(*[1500] * 7)[:-1]),  # known types, wrong length
    (hp.Msg.PING, b"\x00"),
    (hp.Msg.SET_LIMITS, b""),
])
def test_only_a_well_formed_frame_of_a_known_type_feeds_the_watchdog(make_core, type_, payload):
    core = make_core()
    energize(core, [1000] * 7)
    ack(core, hp.Msg.SET_TARGETS, targets(*[2000] * 7), now=20)  # the last well-formed frame
    for t in range(60, 2020, 40):  # good CRC every 40 ms, but not a message the arm understands
        core.run(t)
        assert ack(core, type_, payload, now=t)[0] in (hp.Status.UNKNOWN_TYPE, hp.Status.BAD_LENGTH)
        if t == 220:
            assert core.mode() == hp.Mode.HOLDING
    core.run(2019)
    assert core.outputs == [1000 + 25 * 9] * 7  # held since 220 (ticks 40..200 moved it)
    core.run(2020)
    assert core.outputs == [0] * 7 and core.mode() == hp.Mode.RELAXED  # relax 2 s after the frame
    assert core.s.rx_frames == 3  # limits, targets (energize) and the last targets only


def test_slew_moves_one_step_per_tick(make_core):
    core = make_core()
    energize(core, [1000, 2000, 1500, 1500, 1500, 1500, 1500])
    ack(core, hp.Msg.SET_TARGETS, targets(1600, 1390, 1500, 1510, 1500, 1500, 1500), now=20)
    seen = []
    for t in range(21, 300):  # the sketch calls update every loop, far more often than a tick
        if core.update(t):
            seen.append((t, core.outputs[:4]))
        if t % 100 == 0:
            ack(core, hp.Msg.PING, now=t)  # keep-alive, no new target
    times = [t for t, _ in seen]
    assert times == list(range(40, 300, 20))
    expect0, expect1 = 1000, 2000
    for _, out in seen:
        expect0, expect1 = min(expect0 + 25, 1600), max(expect1 - 25, 1390)
        assert out == [expect0, expect1, 1500, 1510]  # a 10 us change lands in one tick


def test_a_late_loop_takes_one_step_not_a_burst(make_core):
    core = make_core()
    energize(core, [1000] * 7)
    ack(core, hp.Msg.SET_TARGETS, targets(*[2000] * 7), now=20)
    assert core.update(150)  # 130 ms late
    assert core.outputs == [1025] * 7
    assert not core.update(160) and core.update(170)
    assert core.outputs == [1050] * 7


def test_hold_then_relax_without_valid_frames(make_core):
    core = make_core()
    energize(core, [1000] * 7)
    ack(core, hp.Msg.SET_TARGETS, targets(*[2000] * 7), now=20)  # the last valid frame
    core.run(219)
    moving = core.outputs[0]
    assert core.mode() == hp.Mode.ACTIVE and moving == 1000 + 25 * 9  # ticks at 40..200
    core.run(220)
    assert core.mode() == hp.Mode.HOLDING and core.targets == core.outputs == [moving] * 7
    core.run(2019)
    assert core.outputs == [moving] * 7  # held: energized, not moving
    assert core.update(2020)  # relax writes at once, not at the next tick
    assert core.outputs == [0] * 7 and core.targets == [0] * 7 and core.mode() == hp.Mode.RELAXED
    assert all(core.pca_frame()[4 + 4 * ch] == 0x10 for ch in range(7))


def test_any_valid_frame_keeps_the_arm_active(make_core):
    core = make_core()
    energize(core, [1000] * 7)
    ack(core, hp.Msg.SET_TARGETS, targets(*[2000] * 7), now=20)
    for t in range(170, 820, 150):
        core.run(t)
        ack(core, hp.Msg.PING, now=t)
    core.run(820)
    assert core.mode() == hp.Mode.ACTIVE and core.outputs[0] == 1000 + 25 * 40  # ticks 40..820


def test_timing_survives_millis_wraparound(make_core):
    start = 2**32 - 150
    core = make_core(start)
    energize(core, [1500] * 7, now=start)
    core.run(start + 199)
    assert core.mode() == hp.Mode.ACTIVE
    core.run(start + 200)
    assert core.mode() == hp.Mode.HOLDING
    core.run(start + 1999)
    assert core.outputs == [1500] * 7
    core.run(start + 2000)
    assert core.outputs == [0] * 7


def test_relax_mask_and_zero_targets_switch_single_channels_off(make_core):
    core = make_core()
    energize(core, [1500] * 7)
    assert ack(core, hp.Msg.RELAX, b"\x40", now=5)[0] == hp.Status.OK
    assert core.update(6) and core.outputs == [1500] * 6 + [0]  # immediately, before the tick
    ack(core, hp.Msg.SET_TARGETS, targets(0, 1500, 1500, 1500, 1500, 1500, 0), now=10)
    core.run(40)
    assert core.outputs == [0] + [1500] * 5 + [0]


def test_re_energising_resumes_from_the_last_pulse_with_slew(make_core):
    core = make_core()
    energize(core, [1200] * 7)
    ack(core, hp.Msg.RELAX, now=10)
    core.run(15)
    ack(core, hp.Msg.SET_TARGETS, targets(*[1800] * 7), now=15)
    core.run(40)
    assert core.outputs == [1225] * 7  # from 1200, one step, not a jump to 1800


def test_pca_counts_match_the_datasheet_formula(make_core):
    core = make_core()
    energize(core, [500, 1000, 1234, 1500, 1777, 2000, 2500])
    frame = core.pca_frame()
    for ch, us in enumerate([500, 1000, 1234, 1500, 1777, 2000, 2500]):
        on, off = struct.unpack_from("<HH", frame, 1 + 4 * ch)
        assert on == 0 and off == ref_counts(us)
    assert ref_counts(1500) == 307  # 1500 us * 25 MHz / (122 * 1e6) = 307.4


@pytest.mark.parametrize("osc", [23_000_000, 24_600_300, 25_000_000, 26_123_400, 27_000_000])
def test_prescale_and_counts_for_calibrated_oscillators(core_lib, osc):
    prescale = int(Fraction(osc, 4096 * 50) + Fraction(1, 2)) - 1
    assert core_lib.evla_prescale_for(osc) == prescale
    for us in range(400, 2701, 7):
        assert core_lib.evla_us_to_counts(us, osc, prescale) == ref_counts(us, osc, prescale)
    assert core_lib.evla_prescale_for(25_000_000) == 121


def test_set_osc_recomputes_prescale_and_restarts_the_pca(make_core):
    core = make_core()
    energize(core, [1500] * 7)
    core.s.pca_reinit = 0
    status, data = ack(core, hp.Msg.SET_OSC, struct.pack("<I", 27_000_000), now=5)
    assert status == hp.Status.OK and data == bytes([131]) and core.s.pca_reinit == 1
    assert struct.unpack_from("<HH", core.pca_frame(), 1)[1] == ref_counts(1500, 27_000_000, 131)
    assert ack(core, hp.Msg.SET_OSC, struct.pack("<I", 19_999_999), now=6)[0] == hp.Status.BAD_VALUE


def test_resynchronises_after_garbage(make_core):
    core = make_core()
    ping = hp.encode_frame(hp.Msg.PING, 3)
    # garbage ended by a delimiter, then a frame: only the frame is answered
    out = hp.FrameDecoder().feed(core.feed(b"\x17\x99\x42\xff\x00" + ping))
    assert [(f.type, f.seq) for f in out] == [(0x82, 3)]
    # garbage glued to a frame spoils that frame; the next one is answered
    out = hp.FrameDecoder().feed(core.feed(b"\x05\x05" + ping + hp.encode_frame(hp.Msg.PING, 4)))
    assert [(f.type, f.seq, f.payload[0]) for f in out if f.payload[0] == 0] == [(0x82, 4, 0)]
    # an overlong run of non-zero bytes is dropped whole, not parsed as a frame
    before = core.s.dropped
    out = hp.FrameDecoder().feed(core.feed(b"\x01" * 300 + b"\x00\x00\x00" + ping))
    assert [(f.type, f.seq) for f in out] == [(0x82, 3)] and core.s.dropped == before + 1
    assert core.outputs == [0] * 7


def test_i2c_errors_are_counted_and_force_a_restart(make_core):
    core = make_core()
    core.lib.evla_note_i2c(core.p, 0)
    assert core.s.flags == 0x01
    core.lib.evla_note_i2c(core.p, 5)
    assert core.s.flags == 0x02 and core.s.i2c_errors == 1 and core.s.pca_reinit == 1
    core.lib.evla_note_i2c(core.p, 2)
    core.lib.evla_note_i2c(core.p, 0)
    assert core.s.flags == 0x03 and core.s.i2c_errors == 2


def test_status_reply(make_core):
    core = make_core(1000)
    energize(core, [1100, 1200, 1300, 1400, 1500, 1600, 0], now=1000)
    send(core, hp.Msg.PING, now=1010, corrupt=True)
    core.run(1050)
    status, data = ack(core, hp.Msg.STATUS, now=1050)
    st = hp.parse_status(data)
    assert status == hp.Status.OK and st.mode == hp.Mode.ACTIVE and st.energized_mask == 0b0111111
    assert st.uptime_ms == 50 and st.since_valid_ms == 50  # the corrupted ping does not count
    assert (st.rx_frames, st.crc_errors, st.dropped) == (3, 1, 0)
    assert st.outputs_us == (1100, 1200, 1300, 1400, 1500, 1600, 0)


def test_replies_that_do_not_fit_are_counted_not_garbled(make_core):
    core = make_core()
    burst = b"".join(hp.encode_frame(hp.Msg.STATUS, s) for s in range(3))
    for b in burst:  # no draining between frames, unlike the sketch
        core.lib.evla_feed(core.p, b, 0)
    frames = hp.FrameDecoder().feed(core.take_tx())
    assert [f.seq for f in frames] == [0, 1] and core.s.tx_overflows == 1
