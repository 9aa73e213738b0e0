"""The camera process over a real Zenoh router: a Truth in, the decodable, exact stereo frame out."""

from __future__ import annotations

import time

import numpy as np
import pytest

from services.camera.core import StereoCamera
from services.camera.render import StereoRenderer
from services.camera.world import build_world
from shared import frames
from shared.bus import AliveSet, Inbox
from shared.keys import Topic
from shared.messages import Fault, FaultEvent, FaultKind, Truth
from shared.rawbus import raw_publisher, subscribe_raw
from tests.conftest import settings_for

pytestmark = pytest.mark.integration


def test_camera_answers_a_truth_with_the_exact_stereo_frame_and_applies_faults(
    router, services, make_bus
) -> None:
    settings = settings_for(router, seed=5)
    services("camera", settings, ["--terrain", "asphalt", "--world-seed", "0"])
    bus = make_bus(router, "tester")
    alive = AliveSet()
    bus.watch_alive(alive.update)
    assert alive.wait_for("r1", {"camera"}, 60.0), "the camera declares its token once its world is built"
    got, events = Inbox(), Inbox()
    subscribe_raw(
        bus,
        Topic.STEREO,
        lambda rid, frame: got.push(frame),
        decode=frames.decode,
        max_bytes=frames.max_frame_bytes(640, 480),
    )
    bus.subscribe_into(events, Topic.FAULT_EVENT)
    truth = bus.publisher(Topic.TRUTH)
    truth.put(Truth(stamp_s=1.25, seq=25, x_m=0.5, y_m=3.0, theta_rad=1.2, v_mps=0.0, omega_radps=0.0))
    item = got.get(30.0)
    assert item is not None, "no stereo frame within 30 s"
    meta, left, right = item
    assert (meta.stamp_s, meta.seq, meta.width_px, meta.height_px) == (1.25, 25, 640, 480)
    # The same world, rig and noise seed rendered here give the same bytes: the process is the core.
    local = StereoCamera(StereoRenderer(build_world("asphalt", 0), noise_seed=5))
    _, exp_l, exp_r = frames.decode(local.frame(1.25, 25, 0.5, 3.0, 1.2))
    assert np.array_equal(left, exp_l) and np.array_equal(right, exp_r)

    bus.publisher(Topic.FAULT).put(
        Fault(stamp_s=1.25, fault_id="bo", kind=FaultKind.CAMERA_BLACKOUT, duration_s=0.1)
    )
    actions = []
    while len(actions) < 1:
        ev = events.get(10.0)
        assert ev is not None, "the camera arms the fault"
        if isinstance(ev.msg, FaultEvent) and ev.msg.service == "camera":
            actions.append(ev.msg.action)
    assert actions == ["armed"]
    for k, stamp in enumerate((1.30, 1.35, 1.40)):
        truth.put(
            Truth(stamp_s=stamp, seq=26 + k, x_m=0.5, y_m=3.0, theta_rad=1.2, v_mps=0.0, omega_radps=0.0)
        )
    delivered = [got.get(20.0) for _ in range(3)]
    assert all(d is not None for d in delivered)
    blackness = [not d[1].any() for d in delivered]  # type: ignore[index]
    assert blackness == [True, True, False], "black for 0.1 s of robot time, then the image is back"


def test_raw_subscriber_drops_oversized_and_malformed_payloads(router, make_bus) -> None:
    bus = make_bus(router, "tester")
    sender = make_bus(router, "sender")
    got = Inbox()
    subscribe_raw(bus, Topic.STEREO, lambda rid, f: got.push(f), decode=frames.decode, max_bytes=1000)
    pub = raw_publisher(sender, Topic.STEREO)
    meta = frames.StereoFrameMeta.model_validate_json(
        b'{"stamp_s":0.5,"seq":1,"rig_id":"t","width_px":8,"height_px":4,"fx_px":5,"fy_px":5,"cx_px":3.5,'
        b'"cy_px":1.5,"baseline_m":0.3,"body_from_camera":[1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1]}'
    )
    img = np.arange(32, dtype=np.uint8).reshape(4, 8)
    big = np.zeros((40, 80), np.uint8)
    # Until the router has propagated the subscription a put reaches no one: send good frames until one lands.
    for _ in range(100):
        pub.put(frames.encode(meta, img, img), 0.5)
        if got.get(0.1) is not None:
            break
    else:
        pytest.fail("the subscriber never received a frame")
    while got.get(0.3) is not None:
        pass
    # Stereo frames are a stream that drops under congestion, so each bad payload is sent until the
    # subscriber has counted one (bounded), then good frames until one lands.
    oversized = frames.encode(meta.model_copy(update={"width_px": 80, "height_px": 40}), big, big)
    deadline = time.monotonic() + 10.0

    def counted() -> bool:
        return bool(bus.stats.oversize.get("stereo") and bus.stats.malformed.get("stereo"))

    while time.monotonic() < deadline and not counted():
        pub.put(oversized, 0.5)
        pub.put(b"GRS1garbage", 0.5)
        time.sleep(0.05)
    assert bus.stats.oversize.get("stereo", 0) >= 1 and bus.stats.malformed.get("stereo", 0) >= 1
    for _ in range(100):
        pub.put(frames.encode(meta, img, img), 0.5)
        item = got.get(0.1)
        if item is not None:
            break
    assert item is not None and np.array_equal(item[1], img), "only good frames arrive"
    while (more := got.get(0.3)) is not None:
        assert more[1].shape == img.shape, "an oversized or malformed payload was delivered"
