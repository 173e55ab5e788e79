"""Mission upload against MAVSDK 4.x as an independent autopilot, and through a lossy link."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.mission_raw_server import MissionRawServerAsync
from mavsdk.asyncio.plugins.telemetry_server import TelemetryServerAsync
from mavsdk.plugins.telemetry_server import (
    AngularVelocityBody,
    EulerAngle,
    PositionNed,
    PositionVelocityNed,
    VelocityNed,
)

from mission.link import MavlinkLink
from mission.mission_items import plan_to_items
from mission.odometry_buffer import OdometryAssembler, OdometryBuffer
from mission.upload import MissionClient
from perception.types import MissionPlan, Waypoint
from sitl_tests.autopilot_peer import AutopilotPeer
from sitl_tests.conftest import wait_until
from sitl_tests.netutil import LossyUdpProxy, free_udp_port

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(90)]

ORIGIN = (47.397742, 8.545594, 488.0)


def fifty_items(include_home: bool = False):
    wps = tuple(Waypoint(np.array([3.0 * i, 1.5 * i, 20.0 + 0.1 * i]), 5.0 if i < 20 else 3.0) for i in range(46))
    items = plan_to_items(MissionPlan(wps, "winch"), ORIGIN, include_home=include_home)
    assert len(items) == 50 + int(include_home)
    return items


@pytest.fixture
async def mavsdk_autopilot():
    port = free_udp_port()
    cfg = Configuration.create_with_component_type(ComponentType.AUTOPILOT)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        server = await m.server_component()
        yield port, MissionRawServerAsync(server), TelemetryServerAsync(server)


async def test_upload_50_items_to_mavsdk_and_read_back(mavsdk_autopilot):
    port, mission_server, _ = mavsdk_autopilot
    received = []

    async def collect():
        async for result, plan in mission_server.subscribe_incoming_mission():
            received.append((result, plan))

    task = asyncio.create_task(collect())
    try:
        async with MavlinkLink(f"udpout:127.0.0.1:{port}", stream_rate_hz=None) as link:
            ap = await link.wait_autopilot(5)
            assert ap.flavour == "generic" and ap.component_id == 1
            items = fifty_items()
            report = await MissionClient(link).upload_and_verify(items)
            assert report.ok and report.verified, report.error
            assert await wait_until(lambda: received, 3)
            plan = received[-1][1]
            assert len(plan.mission_items) == len(items)
            got = plan.mission_items[5]
            assert (got.command, got.frame, got.x, got.y) == (items[5].command, items[5].frame, items[5].x, items[5].y)
            print(f"\nMAVSDK: {len(items)} items uploaded in {report.upload_s * 1000:.0f} ms, "
                  f"read back in {report.verify_s * 1000:.0f} ms")
    finally:
        task.cancel()


MISSION_MSG_IDS = (39, 40, 44, 47, 51, 73)


async def test_upload_to_mavsdk_with_loss_and_duplication(mavsdk_autopilot):
    """MAVSDK serves the read-back strictly in sequence: lost replies are re-requested in order."""
    port, _, _ = mavsdk_autopilot
    with LossyUdpProxy(port, drop=0.05, dup=0.1, seed=3) as proxy:
        async with MavlinkLink(f"udpout:127.0.0.1:{proxy.port}", stream_rate_hz=None) as link:
            await link.wait_autopilot(5)
            items = fifty_items()[:20]
            report = await MissionClient(link, item_timeout_s=1.0, retries=5).upload_and_verify(items)
            assert report.ok and report.verified, report.error
            lost = [m for _, m, _ in proxy.lost if m in MISSION_MSG_IDS]
            assert lost, "the seeded rule drops mission packets on this run's messages"
            # every read-back request or reply the rule dropped was asked for again
            readback_lost = len(proxy.lost_messages("up", 51)) + len(proxy.lost_messages("down", 73))
            assert report.resends >= 1 or readback_lost == 0
            print(f"\nMAVSDK lossy: {len(lost)} mission packets lost, {readback_lost} in the read-back; "
                  f"resends {report.resends}, duplicates {report.duplicates}")


async def test_mavsdk_telemetry_server_feeds_odometry(mavsdk_autopilot):
    """TelemetryServer publishes NED position + attitude; the buffer holds the ENU equivalent."""
    port, _, telemetry = mavsdk_autopilot
    async with MavlinkLink(f"udpout:127.0.0.1:{port}", stream_rate_hz=None) as link:
        await link.wait_autopilot(5)
        buf = OdometryBuffer()
        link.add_listener(OdometryAssembler(buf, link.boot_to_companion, max_attitude_age_s=5.0).handle)
        for _ in range(20):
            await telemetry.publish_attitude(EulerAngle(0.0, 0.0, 90.0, 0), AngularVelocityBody(0.0, 0.0, 0.0))
            await telemetry.publish_position_velocity_ned(
                PositionVelocityNed(PositionNed(10.0, -4.0, -25.0), VelocityNed(1.0, 2.0, -0.5)))
            if len(buf):
                break
            await asyncio.sleep(0.1)
        s = buf.latest
        assert s is not None, "no odometry assembled from MAVSDK telemetry"
        np.testing.assert_allclose(s.pos_enu_m, [-4.0, 10.0, 25.0], atol=1e-4)
        np.testing.assert_allclose(s.vel_enu_m_s, [2.0, 1.0, 0.5], atol=1e-4)


@pytest.mark.parametrize("drop,dup", [(0.15, 0.1)])
async def test_upload_with_dropped_and_duplicated_packets(drop, dup):
    """50 items to the ArduPilot-like peer (MISSION_REQUEST, home at 0) through a lossy link."""
    ap_port = free_udp_port()
    with AutopilotPeer(ap_port) as peer, LossyUdpProxy(ap_port, drop=drop, dup=dup, seed=7) as proxy:
        peer.mission = []
        async with MavlinkLink(f"udpout:127.0.0.1:{proxy.port}", stream_rate_hz=None) as link:
            await link.wait_autopilot(10)
            items = fifty_items(include_home=True)
            t0 = time.monotonic()
            report = await MissionClient(link, item_timeout_s=0.3, retries=10).upload_and_verify(items, skip_home=True)
            assert report.ok and report.verified, report.error
            assert len(peer.mission) == len(items) and peer.mission_uploads == 1
            # Each item copy the rule dropped on its way up had to be sent again, either after our
            # timeout (a resend) or because the autopilot asked again (a duplicate request).
            lost_items = proxy.lost_messages("up", 73)
            assert lost_items, "the seeded rule drops some of these 51 items"
            assert report.resends + report.duplicates >= len(lost_items)
            print(f"\nlossy ({drop:.0%} drop, {dup:.0%} dup): {len(items)} items in {time.monotonic() - t0:.2f} s; "
                  f"resends {report.resends}, duplicate requests {report.duplicates}; proxy dropped {proxy.dropped}")


async def test_failed_upload_keeps_previous_mission():
    ap_port = free_udp_port()
    with AutopilotPeer(ap_port) as peer, LossyUdpProxy(ap_port) as proxy:
        async with MavlinkLink(f"udpout:127.0.0.1:{proxy.port}", stream_rate_hz=None) as link:
            await link.wait_autopilot(10)
            client = MissionClient(link, item_timeout_s=0.2, retries=3)
            first = await client.upload_and_verify(fifty_items(True)[:10], skip_home=True)
            assert first.ok
            before = list(peer.mission)
            # cut the link after the first requests: the upload cannot complete
            proxy.drop = 1.0
            report = await client.upload_and_verify(fifty_items(True), skip_home=True)
            assert not report.ok and report.previous_mission == "kept"
            assert "timed out" in report.error
            assert peer.mission == before
