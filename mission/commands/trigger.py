"""``dropzone trigger``: ground-station side — start a survey and follow it to the result."""

from __future__ import annotations

import argparse
import asyncio

from mission.ground import RESULT_NAMES, RejectResult, reject_zone, trigger_survey
from mission.link import MavlinkLink
from mission.mavlink_env import mavlink2 as mavlink
from perception.errors import InputError, LinkError, UploadFailed


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("trigger", help="ground station: send the survey command and print progress")
    p.add_argument("--connect", required=True, help="MAVLink URI towards the vehicle (e.g. udpout:127.0.0.1:14550)")
    p.add_argument("--duration", type=float, default=30.0, help="survey seconds (param1)")
    p.add_argument("--max-frames", type=int, default=0, help="frame limit, 0 = none (param2)")
    p.add_argument("--auto", action="store_true", help="upload the mission without further confirmation")
    p.add_argument("--start", action="store_true", help="also switch to AUTO and start the mission")
    p.add_argument("--wait", action="store_true", help="follow progress until the final result")
    p.add_argument("--sysid", type=int, default=255, help="our (ground station) system id")
    p.add_argument("--target", help="companion SYSID/COMPID (default: first component-191 heartbeat)")
    p.add_argument("--timeout", type=float, default=900.0, help="give up waiting after this many seconds")
    p.add_argument("--reject", type=int, nargs="?", const=0, default=None, metavar="RANK",
                   help="instead of a survey: reject zone RANK of the mission being flown (no RANK or 0: the zone "
                        "being approached) and wait until the mission to the next zone is verified")
    p.set_defaults(func=run)


async def _trigger(args: argparse.Namespace):
    target = None
    if args.target:
        a, _, b = args.target.partition("/")
        target = (int(a), int(b or 191))
    async with MavlinkLink(args.connect, system_id=args.sysid, component_id=mavlink.MAV_COMP_ID_MISSIONPLANNER,
                           mav_type=mavlink.MAV_TYPE_GCS, stream_rate_hz=None, adopt_system_id=False) as link:
        if args.reject is not None:
            return await reject_zone(link, args.reject, target=target, timeout_s=args.timeout,
                                     on_line=lambda s: print(s, flush=True))
        mode = 2 if args.start else (1 if args.auto else 0)
        return await trigger_survey(link, args.duration, args.max_frames, mode, wait=args.wait, target=target,
                                    timeout_s=args.timeout, on_line=lambda s: print(s, flush=True))


def run(args: argparse.Namespace) -> int:
    if args.reject is not None and args.reject < 0:
        raise InputError(f"--reject RANK must be >= 0, got {args.reject}")
    res = asyncio.run(_trigger(args))
    print(f"elapsed {res.elapsed_s:.2f} s")
    if isinstance(res, RejectResult):
        if not res.ok:
            name = RESULT_NAMES.get(res.final, res.final) if res.final is not None else "unanswered"
            raise UploadFailed(f"reject {name}" + (f": {res.reason}" if res.reason else ""))
        print(f"now flying to zone {res.zone_rank}")
        return 0
    if res.first != mavlink.MAV_RESULT_ACCEPTED:
        raise LinkError(f"survey refused: {RESULT_NAMES.get(res.first, res.first)}")
    if res.final not in (None, mavlink.MAV_RESULT_ACCEPTED):
        raise UploadFailed(f"survey {res.survey_id} ended {RESULT_NAMES.get(res.final, res.final)}"
                           + (f": {res.reason}" if res.reason else ""))
    return 0
