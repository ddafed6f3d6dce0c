"""run.mcap: round trip, byte determinism, Foxglove schemas, truncated/corrupt/non-MCAP files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from percopt_cli.core.config import ExperimentConfig, config_to_dict
from percopt_cli.core.errors import DataError
from percopt_cli.io.runlog import EPOCH_NS, JSON_SCHEMAS, read_run, topic, write_run
from percopt_cli.runs.simulate import RunResult, Trajectory
from percopt_cli.world.scene import Scene

E, K1, H = 3, 21, 16


def synthetic_config(log_episodes: int = 2, **sim) -> ExperimentConfig:
    cfg = ExperimentConfig()
    cfg.simulation.horizon = K1 - 1
    cfg.simulation.log_episodes = log_episodes
    for key, value in sim.items():
        setattr(cfg.simulation, key, value)
    return cfg


def synthetic_trajectory(cfg: ExperimentConfig, label: str, seed: int, diverge: bool = True) -> Trajectory:
    """A made-up but shape-true trajectory: a drive along the west road, episode 2 diverging."""
    rng = np.random.default_rng(seed)
    tau = cfg.simulation.tau
    t = np.arange(K1) * tau
    scene = Scene.from_config(cfg.scene)
    a = -0.87 + 0.03 * np.arange(K1)[None, :] + 0.01 * rng.standard_normal((E, 1))
    b = -0.14 + 0.02 * np.sin(np.arange(K1))[None, :] * (1 + np.arange(E))[:, None]
    theta = np.broadcast_to(np.linspace(0, 0.5, K1), (E, K1))
    x = np.stack([a, b, theta], axis=-1).astype(np.float64)
    alive = np.ones((E, K1), dtype=bool)
    status = ["ok"] * E
    if diverge:
        alive[2, 15:] = False
        x[2, 15:] = np.nan
        status[2] = "diverged: state is not finite"
    r = x[..., :2].copy()
    x_hat = r + 0.01 * rng.standard_normal(r.shape)
    u = r + 0.05 * rng.standard_normal(r.shape)
    u_star = r + 0.02 * rng.standard_normal(r.shape)
    x_star = np.concatenate([u_star, x[..., 2:]], axis=-1)
    r_star = u_star.copy()
    z = np.sqrt(np.sum((r - r_star) ** 2, -1) + np.sum((u - u_star) ** 2, -1))
    r_err = np.linalg.norm(r - r_star, axis=-1)
    clear = scene.obstacle_clearance(np.nan_to_num(r.reshape(-1, 2))).reshape(E, K1, -1)
    clear[~alive] = np.nan
    n_obs = clear.shape[-1]
    geo = scene.obstacle_geometry(np.nan_to_num(x_hat.reshape(-1, 2)))
    a_hp, b_hp = geo.halfplanes(0.07)
    halfplanes = np.concatenate([a_hp, b_hp[..., None]], axis=-1).reshape(E, K1, n_obs, 3)
    images = rng.integers(0, 256, size=(2, K1, H, H, 3), dtype=np.uint8) if label == "perception" else None
    dense_t = np.linspace(0, t[-1], 4 * (K1 - 1) + 1)
    dense_x = np.stack([np.interp(dense_t, t, np.nan_to_num(x[0, :, j])) for j in range(3)], -1)[None]
    return Trajectory(
        t=t, x=x, r=r, x_hat=x_hat, u=u, u_star=u_star, x_star=x_star, r_star=r_star, z_norm=z, r_err=r_err,
        lambda_k=np.exp(-0.1 * np.arange(K1)), waypoint=np.minimum(np.arange(K1) // 7, 4)[None].repeat(E, 0),
        fault=rng.random((E, K1)) < 0.1, clearance=clear, alive=alive, status=tuple(status), label=label,
        dense_t=dense_t, dense_x=dense_x, halfplanes=halfplanes, images=images,
        timings={"control": 0.125, "dynamics": 0.5}, optimum_ok=np.ones((E, K1), dtype=bool), x0=x[:, 0].copy(),
        held=(held := rng.random((E, K1)) < 0.2), gated=held & (rng.random((E, K1)) < 0.5),
        confidence=np.where(rng.random((E, K1)) < 0.1, np.nan, rng.random((E, K1))) if label == "perception" else None,
    )


def synthetic_run(cfg: ExperimentConfig | None = None, seed: int = 3) -> tuple[RunResult, ExperimentConfig]:
    cfg = cfg or synthetic_config()
    run = RunResult(perception=synthetic_trajectory(cfg, "perception", seed),
                    oracle=synthetic_trajectory(cfg, "oracle", seed + 1, diverge=False),
                    config=config_to_dict(cfg), seed=cfg.seed)
    return run, cfg


def assert_same_trajectory(a: Trajectory, b: Trajectory, images: bool = True) -> None:
    for name in ("t", "x", "r", "x_hat", "u", "u_star", "x_star", "r_star", "z_norm", "r_err", "lambda_k",
                 "clearance", "dense_t", "dense_x", "x0"):
        # JSON floats are written with repr and protobuf doubles are exact: equal bits (NaN where NaN).
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for name in ("waypoint", "fault", "alive", "optimum_ok", "held", "confidence", "gated"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.status == b.status
    assert a.label == b.label
    assert b.timings == {}  # wall-clock figures are not logged: same run, same bytes
    if images:
        np.testing.assert_array_equal(a.images, b.images)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    run, cfg = synthetic_run()
    path = tmp_path_factory.mktemp("run") / "run.mcap"
    write_run(path, run, cfg, model_hash="ab" * 32)
    return path, run, cfg


def test_round_trip_restores_both_trajectories_exactly(written):
    path, run, cfg = written
    log = read_run(path)
    assert log.complete and log.samples_read == K1 == log.samples_total
    assert log.model_hash == "ab" * 32
    assert log.run.seed == run.seed
    assert log.run.config == run.config
    assert log.config() == cfg
    assert_same_trajectory(run.perception, log.run.perception)
    assert_same_trajectory(run.oracle, log.run.oracle, images=False)
    assert log.run.oracle.images is None
    # Half-planes are logged for the episodes in full (2 of 3); the others read back as NaN.
    np.testing.assert_array_equal(log.run.perception.halfplanes[:2], run.perception.halfplanes[:2])
    assert np.isnan(log.run.perception.halfplanes[2]).all()


def test_same_run_gives_the_same_bytes(tmp_path, written):
    path, run, cfg = written
    again = tmp_path / "again.mcap"
    write_run(again, synthetic_run()[0], cfg, model_hash="ab" * 32)
    assert again.read_bytes() == path.read_bytes()
    # A different seed of the synthetic data changes the bytes (the test can fail).
    other = tmp_path / "other.mcap"
    write_run(other, synthetic_run(seed=4)[0], cfg, model_hash="ab" * 32)
    assert other.read_bytes() != path.read_bytes()


def _independent_decoders(schemas) -> dict[int, object]:
    """A decoder per schema id that is not percopt's: protobuf's descriptor pool built from
    the schema bytes (a FileDescriptorSet) for protobuf, ``json.loads`` for JSON."""
    out = {}
    for sid, schema in schemas.items():
        if schema.encoding == "protobuf":
            pool = descriptor_pool.DescriptorPool()
            files = {fd.name: fd for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file}

            def add(name, pool=pool, files=files):
                fd = files.pop(name, None)
                if fd is not None:
                    for dep in fd.dependency:
                        add(dep)
                    pool.Add(fd)

            while files:
                add(next(iter(files)))
            out[sid] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name)).FromString
        else:
            assert schema.encoding == "jsonschema", schema.encoding
            out[sid] = json.loads
    return out


def _read_all(path: Path) -> tuple[dict[str, list], dict[str, object], list, dict]:
    """Every message of the file by topic as (log_time, decoded, schema name), decoded independently."""
    seen: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        decoders = _independent_decoders(summary.schemas)
        for schema, channel, message in reader.iter_messages():
            seen.setdefault(channel.topic, []).append((message.log_time, decoders[schema.id](message.data), schema.name))
        attachments = list(reader.iter_attachments())
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return seen, {s.name: s for s in summary.schemas.values()}, attachments, metadata


def test_every_topic_decodes_with_an_independent_decoder(written):
    path, run, cfg = written
    seen, schemas, _, _ = _read_all(path)
    per_episode = {f"{p}/episode_{e}/{n}" for p in ("", "/oracle") for e in range(2)
                   for n in ("control", "metrics")}
    expected = per_episode | {"/episode_0/camera", "/episode_1/camera", "/tf", "/scene", "/episodes",
                              "/oracle/episodes", "/poses", "/oracle/poses"}
    assert set(seen) == expected
    for name in expected - {"/tf", "/scene"}:
        assert len(seen[name]) == K1, name  # one record per sample
    assert schemas["percopt.Batch"].encoding == "protobuf"
    assert schemas["foxglove.PosesInFrame"].encoding == "protobuf"


def test_log_times_are_epoch_plus_simulated_time_and_foxglove_messages_decode(written):
    path, run, cfg = written
    tau = cfg.simulation.tau
    seen, schemas, attachments, metadata = _read_all(path)
    for name in ("foxglove.FrameTransforms", "foxglove.PosesInFrame", "foxglove.CompressedImage", "foxglove.SceneUpdate"):
        assert schemas[name].encoding == "protobuf"
    for name, data in JSON_SCHEMAS.items():
        assert schemas[name].encoding == "jsonschema" and schemas[name].data == data
        doc = json.loads(schemas[name].data)
        text = json.dumps(doc)
        assert "$ref" not in text and "anyOf" not in text
        assert all(isinstance(p["type"], str) for p in doc["properties"].values())
    tfs = seen["/tf"]
    assert len(tfs) == 2 * K1  # one per sample and loop
    for k, (ns, msg, _) in enumerate(tfs[0::2]):  # the perception loop's (written first at each sample)
        assert ns == EPOCH_NS + round(k * tau * 1e9)
        (tf,) = [t for t in msg.transforms if t.child_frame_id == "episode_1/vehicle"]
        assert tf.parent_frame_id == "map" and (tf.timestamp.seconds, tf.timestamp.nanos) == divmod(ns, 10**9)
        want = np.nan_to_num(run.perception.x[1, k], nan=0.0)
        assert (tf.translation.x, tf.translation.y, tf.translation.z) == (want[0], want[1], 0.0)
        theta = 2 * math.atan2(tf.rotation.z, tf.rotation.w)
        assert theta == pytest.approx(want[2], abs=1e-12)
    cam = seen[topic("perception", 0, "camera")]
    assert cam[3][1].format == "png"  # simulation.image_encoding's default: lossless (test_foxglove.py: raw, jpeg)
    png = cv2.imdecode(np.frombuffer(cam[3][1].data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert png.tolist() == run.perception.images[0, 3].tolist()
    assert topic("perception", 2, "metrics") not in seen  # only log_episodes = 2 in full
    assert topic("oracle", 0, "camera") not in seen
    assert seen["/episode_0/metrics"][5][1]["z_norm"] == run.perception.z_norm[0, 5]
    assert seen["/oracle/episode_1/control"][4][1]["u"] == list(run.oracle.u[1, 4])
    tf = seen["/tf"][0][1]
    assert {t.child_frame_id for t in tf.transforms} == {"episode_0/vehicle", "episode_1/vehicle"}
    scene0 = seen["/scene"][0][1]
    assert {e.id for e in scene0.entities} == {"road", "obstacles", "waypoints"}
    assert len(scene0.entities[2].spheres) == len(cfg.scene.waypoints)
    assert [a.name for a in attachments][0] == "config.yaml"
    assert metadata["percopt"]["seed"] == str(cfg.seed)
    assert metadata["percopt"]["format"] == "2"
    assert "diverged" in metadata["percopt.result"]["status_perception"]


def test_the_vehicle_has_a_frame_locked_body_of_its_size(written):
    path, _, cfg = written
    seen, _, _, _ = _read_all(path)
    bodies = [e for _, msg, _ in seen["/scene"] for e in msg.entities if e.id.endswith("/body")]
    assert {e.frame_id for e in bodies} == {f"{p}episode_{e}/vehicle" for p in ("", "oracle/") for e in range(2)}
    size = cfg.render.vehicle_size
    for ent in bodies:
        assert ent.frame_locked and len(ent.cubes) == 1
        cube = ent.cubes[0]
        assert (cube.size.x, cube.size.y, cube.size.z) == (size, size, size)
        assert (cube.pose.position.x, cube.pose.position.y) == (0.0, 0.0)  # centred on the vehicle's frame
        assert ent.lifetime.seconds == 0 and ent.lifetime.nanos == 0  # forever: it follows /tf


def test_the_estimate_is_a_position_without_a_heading(written):
    path, run, _ = written
    seen, _, _, _ = _read_all(path)
    for label, tr in (("perception", run.perception), ("oracle", run.oracle)):
        name = ("oracle/" if label == "oracle" else "") + "episode_1/estimate"
        ents = [(ns, e) for ns, upd, _ in seen["/scene"] for e in upd.entities if e.id == name]
        assert [ns for ns, _ in ents] == [EPOCH_NS + round(k * 0.05 * 1e9) for k in range(K1)]  # one per sample
        for k, (_, ent) in enumerate(ents):
            assert ent.frame_id == "map" and not ent.arrows and len(ent.spheres) == 1
            sph = ent.spheres[0]
            assert (sph.pose.position.x, sph.pose.position.y) == tuple(tr.x_hat[1, k])
            q = sph.pose.orientation
            assert (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.0, 1.0)  # no heading: the true one is not borrowed
    assert not any(e.id.startswith("episode_2") for _, upd, _ in seen["/scene"] for e in upd.entities)


def test_all_episode_records_are_protobuf_arrays(written):
    path, run, _ = written
    seen, schemas, _, _ = _read_all(path)
    for label, tr in (("perception", run.perception), ("oracle", run.oracle)):
        batches = seen[topic(label, None, "episodes")]
        for k, (ns, b, _) in enumerate(batches):
            assert ns == EPOCH_NS + round(k * 0.05 * 1e9)
            assert b.k == k and b.t == tr.t[k] and b.episodes == E and b.state_dim == 3 and b.n_obs == 3
            x = np.array(b.x).reshape(E, 3)
            np.testing.assert_array_equal(x, tr.x[:, k])  # exact, NaN where NaN (episode 2 from k = 15)
            np.testing.assert_array_equal(np.array(b.z_norm), tr.z_norm[:, k])
            np.testing.assert_array_equal(np.array(b.clearance).reshape(E, 3), tr.clearance[:, k])
            assert list(b.waypoint) == tr.waypoint[:, k].tolist()
            assert list(b.fault) == tr.fault[:, k].tolist() and list(b.alive) == tr.alive[:, k].tolist()
            assert list(b.held) == tr.held[:, k].tolist() and list(b.gated) == tr.gated[:, k].tolist()
            if tr.confidence is None:
                assert len(b.confidence) == 0
            else:
                np.testing.assert_array_equal(np.array(b.confidence), tr.confidence[:, k])
        poses = seen[topic(label, None, "poses")]
        for k, (_, p, _) in enumerate(poses):
            assert p.frame_id == "map" and len(p.poses) == E
            got = np.array([[q.position.x, q.position.y] for q in p.poses])
            np.testing.assert_array_equal(got, np.nan_to_num(tr.r[:, k], nan=0.0))
            th = np.array([2 * math.atan2(q.orientation.z, q.orientation.w) for q in p.poses])
            np.testing.assert_allclose(th, np.nan_to_num(tr.x[:, k, 2], nan=0.0), atol=1e-12)
    fields = {f.name: f for f in descriptor_pb2.FileDescriptorSet.FromString(schemas["percopt.Batch"].data)
              .file[0].message_type[0].field}
    assert fields["z_norm"].type == descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE
    assert fields["z_norm"].label == descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED


def test_json_records_follow_their_schema(written):
    path, run, _ = written
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        recs = {}
        for schema, channel, message in reader.iter_messages(topics=["/episode_0/control", "/episode_1/metrics"]):
            recs.setdefault(channel.topic, []).append((json.loads(schema.data), json.loads(message.data)))
    types = {"number": (int, float), "integer": int, "boolean": bool, "array": list, "string": str}
    for entries in recs.values():
        for schema, rec in entries:
            assert set(rec) == set(schema["properties"])
            for key, value in rec.items():
                if value is not None:
                    assert isinstance(value, types[schema["properties"][key]["type"]]), key
    m = recs["/episode_1/metrics"][7][1]
    assert m["z_norm"] == run.perception.z_norm[1, 7]
    assert m["perception_error"] == pytest.approx(np.linalg.norm(run.perception.x_hat[1, 7] - run.perception.r[1, 7]))
    assert m["faults"] == int(run.perception.fault[1, :8].sum())
    assert m["held"] == bool(run.perception.held[1, 7]) and m["gated"] == bool(run.perception.gated[1, 7])
    conf = run.perception.confidence[1, 7]
    assert (m["confidence"] is None) if np.isnan(conf) else (m["confidence"] == conf)


def test_non_finite_values_are_null_in_the_per_episode_records(tmp_path):
    cfg = synthetic_config(log_episodes=0)  # 0: every episode in full
    run, _ = synthetic_run(cfg)
    write_run(tmp_path / "run.mcap", run, cfg)
    with open(tmp_path / "run.mcap", "rb") as fh:
        msgs = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(topics=["/episode_2/metrics"])]
    assert msgs[14]["z_norm"] == run.perception.z_norm[2, 14] and msgs[14]["alive"] is True
    assert msgs[16]["z_norm"] is None and msgs[16]["alive"] is False  # diverged at k = 15
    back = read_run(tmp_path / "run.mcap").run
    np.testing.assert_array_equal(back.perception.halfplanes, run.perception.halfplanes)


def test_truncated_file_says_how_many_samples_can_be_salvaged(tmp_path):
    cfg = synthetic_config(log_episodes=1)
    run, _ = synthetic_run(cfg)
    path = tmp_path / "run.mcap"
    write_run(path, run, cfg, chunk_size=4096)  # small chunks: a cut keeps the earlier ones
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError) as exc:
        read_run(cut)
    msg = exc.value.problems[0]
    assert "truncated" in msg and f"of {K1} samples" in msg
    n = int(msg.split(": ")[-1].split(" of ")[0].split()[-1])
    assert 0 < n < K1
    log = read_run(cut, salvage=True)
    assert log.samples_read == n and not log.complete
    full = read_run(path).run
    np.testing.assert_array_equal(log.run.perception.x, full.perception.x[:, :n])
    np.testing.assert_array_equal(log.run.oracle.z_norm, full.oracle.z_norm[:, :n])
    # Episode 2 diverged at k = 15 > n: alive at the cut, so 'truncated' for all three.
    assert log.run.perception.status == ("truncated",) * 3


def _damaged_read_error(tmp_path, data: bytearray) -> str:
    """Write damaged bytes to a file, read it back, and return the DataError's one line."""
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(DataError) as exc:
        read_run(bad)
    (msg,) = exc.value.problems
    return msg


def test_corrupt_chunk_is_reported_with_the_salvage_count(tmp_path, written):
    path, _, _ = written
    data = bytearray(path.read_bytes())
    # Flip a byte in the middle of the data section (inside a compressed chunk).
    i = len(data) // 3
    data[i] ^= 0xFF
    msg = _damaged_read_error(tmp_path, data)
    assert "corrupt" in msg and "samples (both loops) could be salvaged" in msg


@pytest.mark.parametrize(
    "content, expect",
    [(None, "no such file"), (b"", "empty"), (b"hello, this is not an mcap file at all", "not an MCAP file")],
)
def test_missing_empty_and_non_mcap_files_are_data_errors(tmp_path, content, expect):
    path = tmp_path / "run.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(DataError) as exc:
        read_run(path)
    assert expect in exc.value.problems[0] and str(path) in exc.value.problems[0]


def test_mcap_without_percopt_metadata_is_refused(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        w.finish()
    with pytest.raises(DataError, match="not a percopt run"):
        read_run(path)


def test_write_run_is_atomic_on_failure(tmp_path):
    run, cfg = synthetic_run()
    path = tmp_path / "run.mcap"

    def boom(n=1):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_run(path, run, cfg, progress=boom)
    assert list(Path(tmp_path).iterdir()) == []


def test_flipped_byte_outside_chunks_fails_the_data_section_crc(tmp_path, written):
    path, _, _ = written
    data = bytearray(path.read_bytes())
    # The config YAML is stored twice (metadata, attachment); damage the attachment's copy.
    needle = b"name: experiment"
    i = data.rfind(needle)
    assert i > data.find(needle) >= 0
    data[i] ^= 0x01
    msg = _damaged_read_error(tmp_path, data)
    assert "crc validation failed" in msg and f"{K1} of {K1} samples" in msg


def test_read_back_run_writes_the_same_bytes_again(tmp_path, written):
    path, _, cfg = written
    log = read_run(path)
    again = write_run(tmp_path / "again.mcap", log.run, log.config(), model_hash=log.model_hash)
    assert again.read_bytes() == path.read_bytes()


def test_foxglove_layout_names_topics_and_fields_the_run_has(written):
    path, _, _ = written
    layout = json.loads((Path(__file__).parents[1] / "docs" / "foxglove-layout.json").read_text())
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    channels = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    panels = layout["configById"]
    assert {p.split("!")[0] for p in panels} == {"3D", "Image", "Plot"}
    shown = panels["3D!percopt-scene"]["topics"]
    for name in shown:
        assert name in channels, name
    assert {"/poses", "/oracle/poses", "/scene", "/tf"} <= set(shown)  # every episode; bodies and estimates
    assert channels[panels["Image!percopt-camera"]["imageMode"]["imageTopic"]].name == "foxglove.CompressedImage"
    plotted = [p["value"] for key, cfg in panels.items() if key.startswith("Plot") for p in cfg["paths"]]
    assert "/episode_0/metrics.z_norm" in plotted and "/oracle/episode_0/metrics.z_norm" in plotted
    assert "/episodes.z_norm[3]" in plotted
    double = descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE
    for value in plotted:
        if value.startswith("/bounds/"):
            continue  # in bounds.mcap: tests/test_certificate.py
        name, field = value.split(".", 1)
        schema = channels[name]
        if schema.encoding == "protobuf":  # an element of a repeated double: name[index]
            base, index = field.rstrip("]").split("[")
            assert int(index) >= 0
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
            (msg,) = [m for f in fds.file for m in f.message_type if f"{f.package}.{m.name}" == schema.name]
            (fd,) = [f for f in msg.field if f.name == base]
            assert fd.type == double and fd.label == descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED, value
        else:
            props = json.loads(schema.data)["properties"]
            assert props[field]["type"] == "number", value


def test_a_format_1_log_still_reads(tmp_path):
    """tests/data/run-format1.mcap was written by percopt's format-1 writer (``/episodes`` as JSON
    with base64 arrays) from ``synthetic_run(synthetic_config(log_episodes=1, log_images=False))``."""
    log = read_run(Path(__file__).parent / "data" / "run-format1.mcap")
    assert log.format == 1 and log.complete and log.samples_read == K1
    assert log.model_hash == "cd" * 32
    run, _ = synthetic_run(synthetic_config(log_episodes=1, log_images=False))
    for got, want in ((log.run.perception, run.perception), (log.run.oracle, run.oracle)):
        for name in ("t", "x", "r", "x_hat", "u", "u_star", "x_star", "r_star", "z_norm", "r_err", "lambda_k",
                     "clearance", "dense_t", "dense_x", "x0", "waypoint", "fault", "alive", "optimum_ok"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
        assert got.status == want.status
        assert got.held is None and got.confidence is None and got.gated is None  # format 1 had none of them
        np.testing.assert_array_equal(got.halfplanes[0], want.halfplanes[0])


def test_a_newer_format_is_refused_in_one_line(tmp_path, written):
    """(The metadata lies outside the chunks: the data-section CRC fails too, but the format is named first.)"""
    path, _, _ = written
    data = path.read_bytes().replace(b'format\x01\x00\x00\x002', b'format\x01\x00\x00\x009', 1)
    assert data != path.read_bytes()
    bad = tmp_path / "newer.mcap"
    bad.write_bytes(data)
    with pytest.raises(DataError) as exc:
        read_run(bad)
    (msg,) = exc.value.problems
    assert "run format 9 is newer than this percopt reads (2); upgrade percopt" in msg
