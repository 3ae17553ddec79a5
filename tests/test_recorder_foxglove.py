"""Foxglove channels: /gps/location, /nav/location (foxglove.LocationFix), /nav/pose."""

import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from companion.recorder import (
    LOCATION_FIX_SCHEMA,
    POSE_IN_FRAME_SCHEMA,
    McapRecorder,
    quat_frd_ned_to_flu_enu,
)
from drivers.samples import GpsFix, GpsFixType
from fusion.frames import euler_to_quat, quat_to_rotmat
from fusion.geodesy import ned_to_geodetic
from test_recorder_mcap import est, gps

LOCATION_FIELDS = {"timestamp", "frame_id", "latitude", "longitude", "altitude",
                   "position_covariance", "position_covariance_type"}
NED_TO_ENU = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
FLU_TO_FRD = np.diag([1.0, -1, -1])


def read(path):
    out, schemas, meta = {}, {}, {}
    with open(path, "rb") as f:
        r = make_reader(f)
        for schema, ch, m in r.iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append(json.loads(m.data))
            schemas[ch.topic] = (schema.name, schema.encoding, json.loads(schema.data))
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    return out, schemas, meta


def test_schemas_match_foxglove_field_names():
    assert set(LOCATION_FIX_SCHEMA["required"]) == LOCATION_FIELDS
    assert set(LOCATION_FIX_SCHEMA["properties"]["timestamp"]["properties"]) == {"sec", "nsec"}
    assert POSE_IN_FRAME_SCHEMA["required"] == ["timestamp", "frame_id", "pose"]
    pose = POSE_IN_FRAME_SCHEMA["properties"]["pose"]["properties"]
    assert set(pose["position"]["properties"]) == {"x", "y", "z"}
    assert set(pose["orientation"]["properties"]) == {"x", "y", "z", "w"}


def test_location_and_pose_channels(tmp_path):
    path = tmp_path / "fox.mcap"
    rec = McapRecorder(path)
    rec.write_gps(gps(0), 100)
    rec.write_gps(GpsFix(t_mono_ns=5, time_utc=None, fix_type=GpsFixType.NO_FIX), 101)
    rec.write_gps(GpsFix(t_mono_ns=6, time_utc=None, fix_type=GpsFixType.FIX_3D,
                         lat_deg=1.0, lon_deg=2.0, alt_msl_m=3.0, h_acc_m=2.0, v_acc_m=4.0), 102)
    e0 = est(0, lat_deg=37.0, lon_deg=-122.0, alt_msl_m=5.0, pos_std_ned_m=(1.0, 2.0, 3.0))
    lat, lon, alt = ned_to_geodetic(10.0, -4.0, -2.0, 37.0, -122.0, 5.0)
    e1 = est(1, lat_deg=lat, lon_deg=lon, alt_msl_m=alt)
    rec.write_state(e0, 200)
    rec.write_state(e1, 201)
    rec.close()
    msgs, schemas, meta = read(path)
    for topic in ("/gps/location", "/nav/location"):
        assert schemas[topic][:2] == ("foxglove.LocationFix", "jsonschema")
    assert schemas["/nav/pose"][:2] == ("foxglove.PoseInFrame", "jsonschema")

    g = msgs["/gps/location"]
    assert len(g) == 2  # the no-fix epoch has no position
    assert set(g[0]) == LOCATION_FIELDS
    assert g[0]["timestamp"] == {"sec": 3, "nsec": 0}
    assert (g[0]["latitude"], g[0]["longitude"], g[0]["altitude"]) == (37.1234567, -122.1, 10.0)
    assert g[0]["position_covariance_type"] == 0 and g[0]["position_covariance"] == [0.0] * 9
    assert g[1]["position_covariance_type"] == 2
    assert g[1]["position_covariance"] == [4.0, 0, 0, 0, 4.0, 0, 0, 0, 16.0]

    n = msgs["/nav/location"]
    assert len(n) == 2 and set(n[0]) == LOCATION_FIELDS
    # ENU order: east variance first, then north, then up
    assert n[0]["position_covariance"] == [4.0, 0, 0, 0, 1.0, 0, 0, 0, 9.0]
    assert n[0]["position_covariance_type"] == 2

    p0, p1 = msgs["/nav/pose"]
    assert p0["frame_id"] == p1["frame_id"] == "local_enu"
    assert p0["pose"]["position"] == {"x": 0.0, "y": 0.0, "z": 0.0}
    pos = p1["pose"]["position"]
    assert (pos["x"], pos["y"], pos["z"]) == pytest.approx((-4.0, 10.0, 2.0), abs=1e-6)
    # est(): identity FRD->NED (facing north, level) -> FLU->ENU is +90 deg about z
    o = p0["pose"]["orientation"]
    assert (o["w"], o["x"], o["y"], o["z"]) == pytest.approx(
        (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)))
    origin = meta["companion.pose_origin"]
    assert (float(origin["lat_deg"]), float(origin["lon_deg"]), float(origin["alt_msl_m"])) == \
           (37.0, -122.0, 5.0)


@pytest.mark.parametrize("rpy_deg", [(0, 0, 0), (10, -20, 135), (-170, 45, -60), (5, 80, 3)])
def test_orientation_conversion_is_the_frame_change(rpy_deg):
    q = euler_to_quat(*(math.radians(a) for a in rpy_deg))
    q_enu = quat_frd_ned_to_flu_enu(q)
    assert q_enu[0] >= 0
    expected = NED_TO_ENU @ quat_to_rotmat(q) @ FLU_TO_FRD
    assert np.allclose(quat_to_rotmat(np.array(q_enu)), expected, atol=1e-12)


def test_foxglove_off(tmp_path):
    rec = McapRecorder(tmp_path / "plain.mcap", foxglove=False)
    rec.write_gps(gps(0), 1)
    rec.write_state(est(0), 2)
    assert rec.close()["counts"] == {"/gps/fix": 1, "/nav/state": 1}
