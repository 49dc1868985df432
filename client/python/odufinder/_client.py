"""The odufinder client: one gRPC channel to a server (or a list of replicas) and its calls.

Every failure is an `odufinder.Error` carrying the gRPC status code and the server's message
(which names the offending value); bad arguments found here, before any call, are
`ValueError` / `TypeError`. Recognize and AddView are retried on UNAVAILABLE within the call's
deadline (Recognize is read-only; AddView carries one request id over its attempts, so a
retried view is stored once). Everything else is sent once.
"""

from __future__ import annotations

import ipaddress
import os
import random
import socket
import time
import uuid
from dataclasses import dataclass, field
from typing import Dict, Iterator, List, Optional, Sequence, Tuple, Union

import grpc

from ._image import ImageLike, image_bytes
from .v1 import odufinder_pb2 as pb
from .v1 import odufinder_pb2_grpc as pb_grpc

DEFAULT_PORT = 50051
_RETRYABLE = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED)


class Error(Exception):
    """A call failed: `code` is the gRPC status code, `message` the server's explanation."""

    def __init__(self, code: grpc.StatusCode, message: str, address: str) -> None:
        super().__init__(f"{code.name}: {message} (server {address})")
        self.code = code
        self.message = message
        self.address = address


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in request-image pixels: it bounds the matched keypoints."""
    x: int
    y: int
    width: int
    height: int


@dataclass(frozen=True)
class Point:
    x: float
    y: float


@dataclass(frozen=True)
class Detection:
    """One object the image shows (or may show: see `accepted`)."""
    label: str
    object_id: int
    view_id: int  # the catalog view that matched best
    score: float  # vocabulary-tree evidence in [0, 2]
    confidence: float  # calibrated probability that the label is right
    accepted: bool  # confidence reached the server's acceptance threshold
    inliers: int  # RANSAC inliers of the verified view (0 = not verified)
    matches: int
    box: Optional[Box]  # when verified
    # When verified: the matched view's corners (its top left, top right, bottom right, bottom
    # left) in request pixels, the object's quadrilateral outline; None otherwise.
    outline: Optional[Tuple[Point, Point, Point, Point]]
    clusters: int  # keypoint clusters that voted for the object
    # With recognize(evidence=True), when verified: indices into Evidence.keypoints of the
    # request keypoints that matched the view (the verified model's inliers).
    matched_keypoints: Tuple[int, ...] = ()


@dataclass(frozen=True)
class Keypoint:
    x: float
    y: float
    size: float  # diameter, request pixels


@dataclass(frozen=True)
class Evidence:
    """What the recognition saw (recognize(evidence=True))."""
    keypoints: Tuple[Keypoint, ...]
    clusters: Tuple[Tuple[int, ...], ...]  # indices into keypoints, per cluster
    radius: float  # the clustering radius, pixels


@dataclass(frozen=True)
class StageTimes:
    decode_ms: float
    features_ms: float
    quantize_ms: float
    cluster_ms: float
    query_ms: float
    verify_ms: float
    total_ms: float


@dataclass(frozen=True)
class Recognition:
    detections: List[Detection]  # best first; accepted before the rest
    unknown: bool  # no detection accepted
    model_version: int
    num_keypoints: int
    num_clusters: int
    times: StageTimes  # server side
    round_trip_ms: float  # measured here, retries included
    evidence: Optional[Evidence] = None  # with recognize(evidence=True)

    @property
    def best(self) -> Optional[Detection]:
        """The best accepted detection, or None when the answer is "unknown"."""
        return self.detections[0] if self.detections and self.detections[0].accepted else None


@dataclass(frozen=True)
class AddViewResult:
    view_id: int
    object_id: int
    duplicate: bool  # the request id was seen before: nothing was added
    model_version: int  # the model that indexed it (0: none yet, in the first retrain)
    num_keypoints: int
    request_id: str  # the one sent


@dataclass(frozen=True)
class ModelStats:
    version: int
    branching: int
    levels: int
    seed: int
    words: int
    views: int
    objects: int
    training_descriptors: int
    sha256: str
    created_at_unix_ms: int
    build_seconds: float


@dataclass(frozen=True)
class RetrainProgress:
    phase: str  # features, tree, index, calibration, swap, done
    done: int
    total: int
    model: Optional[ModelStats]  # on the last message (phase "done")


@dataclass(frozen=True)
class ObjectInfo:
    object_id: int
    label: str
    num_views: int
    created_at_unix_ms: int


@dataclass(frozen=True)
class ViewInfo:
    view_id: int
    object_id: int
    label: str
    request_id: str
    source: str
    robot_id: str
    image_width: int
    image_height: int
    num_keypoints: int
    created_at_unix_ms: int


@dataclass(frozen=True)
class Stats:
    objects: int
    views: int
    words: int
    model_version: int
    index_memory_bytes: int
    uptime_seconds: float
    retrain_running: bool
    retrain_progress: Optional[RetrainProgress]
    recognize_calls: int
    add_view_calls: int
    calls_by_identity: Dict[str, int] = field(default_factory=dict)
    calls_by_robot: Dict[str, int] = field(default_factory=dict)  # Recognize/AddView per robot_id


# The retrain options and where each goes in RetrainRequest (proto/odufinder/v1).
_RETRAIN_TOP = ("branching", "levels", "seed", "max_iterations", "max_training_descriptors")
_RETRAIN_FEATURES = ("max_image_side", "min_image_side", "contrast_threshold", "max_keypoints",
                     "root_sift", "upsample_first_octave", "edge_threshold", "extractor")
_RETRAIN_INDEX = ("stop_word_fraction", "idf_refresh_fraction")


def _with_port(entry: str) -> Tuple[str, str]:
    """(host, "host:port") of one HOST[:PORT] entry; the port defaults to 50051."""
    if entry.startswith("["):  # [v6] or [v6]:port
        end = entry.find("]")
        if end < 0:
            raise ValueError(f"address {entry!r}: unterminated '['")
        host, rest = entry[1:end], entry[end + 1:]
        if rest and not rest.startswith(":"):
            raise ValueError(f"address {entry!r}: expected ':PORT' after ']'")
        port = rest[1:] if rest else str(DEFAULT_PORT)
        shown = f"[{host}]"
    elif entry.count(":") > 1:  # a bare IPv6 literal
        host, port, shown = entry, str(DEFAULT_PORT), f"[{entry}]"
    else:
        host, _, port = entry.partition(":")
        port = port or str(DEFAULT_PORT)
        shown = host
    if not host:
        raise ValueError(f"address {entry!r} has no host")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"address {entry!r}: port {port!r} is not 1..65535")
    return host, f"{shown}:{port}"


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def channel_target(address: str) -> Tuple[str, bool]:
    """gRPC's target for `address`, and whether every host in it is loopback.

    HOST[:PORT] (port 50051 when left out); a comma-separated list of them (replicas), turned
    into gRPC's static list with host names resolved now; or gRPC's own dns:/// ipv4: ipv6:
    unix: syntax, passed through.
    """
    address = address.strip()
    if not address:
        raise ValueError("server address is empty")
    if address.startswith("unix:"):
        return address, True
    if address.startswith(("dns:", "ipv4:", "ipv6:")):
        return address, False
    entries = [e.strip() for e in address.split(",")]
    if any(not e for e in entries):
        raise ValueError(f"address list {address!r} has an empty entry")
    parsed = [_with_port(e) for e in entries]
    loopback = all(_is_loopback(h) for h, _ in parsed)
    if len(parsed) == 1:
        return parsed[0][1], loopback
    resolved: List[str] = []
    families = set()
    for (host, hostport) in parsed:
        port = hostport.rsplit(":", 1)[1]
        try:
            ip = ipaddress.ip_address(host)
        except ValueError:
            try:
                ip = ipaddress.ip_address(
                    socket.getaddrinfo(host, None, socket.AF_INET)[0][4][0])
            except socket.gaierror as e:
                raise Error(grpc.StatusCode.UNAVAILABLE, f"{host} does not resolve: {e}",
                            address) from None
        families.add(ip.version)
        resolved.append(f"[{ip}]:{port}" if ip.version == 6 else f"{ip}:{port}")
    if len(families) > 1:
        raise ValueError(f"address list {address!r} mixes IPv4 and IPv6")
    return ("ipv6:" if 6 in families else "ipv4:") + ",".join(resolved), loopback


def _pem(value: Union[None, bytes, str, "os.PathLike[str]"], what: str) -> Optional[bytes]:
    if value is None:
        return None
    if isinstance(value, bytes):
        data = value
    else:
        try:
            with open(value, "rb") as f:
                data = f.read()
        except OSError as e:
            raise ValueError(f"{what} {os.fspath(value)!r}: {e.strerror}") from None
    if b"-----BEGIN" not in data:
        raise ValueError(f"{what} is not PEM (no -----BEGIN line)")
    return data


def _check_text(name: str, value: str, max_len: int) -> bytes:
    if not isinstance(value, str):
        raise TypeError(f"{name} is a {type(value).__name__}, must be str")
    b = value.encode("utf-8")
    if len(b) > max_len:
        raise ValueError(f"{name} is {len(b)} bytes, at most {max_len}")
    return b


def _box(d: "pb.Detection") -> Optional[Box]:
    if not d.HasField("box"):
        return None
    return Box(d.box.x, d.box.y, d.box.width, d.box.height)


def _detection(d: "pb.Detection") -> Detection:
    outline = None
    if len(d.outline) == 4:
        p = [Point(q.x, q.y) for q in d.outline]
        outline = (p[0], p[1], p[2], p[3])
    return Detection(label=d.label, object_id=d.object_id, view_id=d.view_id, score=d.score,
                     confidence=d.confidence, accepted=d.accepted, inliers=d.inliers,
                     matches=d.matches, box=_box(d), outline=outline, clusters=d.clusters,
                     matched_keypoints=tuple(d.matched_keypoints))


def _model(m: "pb.ModelStats") -> ModelStats:
    return ModelStats(m.version, m.branching, m.levels, m.seed, m.words, m.views, m.objects,
                      m.training_descriptors, m.sha256, m.created_at_unix_ms, m.build_seconds)


def _progress(p: "pb.RetrainProgress") -> RetrainProgress:
    return RetrainProgress(p.phase, p.done, p.total,
                           _model(p.model) if p.HasField("model") else None)


def _object(o: "pb.ObjectInfo") -> ObjectInfo:
    return ObjectInfo(o.object_id, o.label, o.num_views, o.created_at_unix_ms)


def _view(v: "pb.ViewInfo") -> ViewInfo:
    return ViewInfo(v.view_id, v.object_id, v.label, v.request_id, v.source, v.robot_id,
                    v.image_width, v.image_height, v.num_keypoints, v.created_at_unix_ms)


class Client:
    """A connection to odufinder-server.

    `address`: HOST[:PORT] (port 50051 when left out), a comma-separated list of replicas, or
    gRPC's dns:///NAME:PORT. `token`: a bearer token (`odufinder token new`), refused without
    TLS to a non-loopback address. `tls_ca`: the site CA (a PEM path or PEM bytes) that the
    server's certificate must chain to; without it the channel is plaintext, which a server
    accepts only on loopback unless started --insecure. `tls_cert` / `tls_key`: this client's
    certificate and key for mTLS. `tls_server_name`: the name the certificate is checked
    against when it is not the address's host. `deadline`: seconds per call (Retrain: none).

    Use as a context manager, or call close(). One Client may be shared by threads.
    """

    def __init__(self, address: str = f"localhost:{DEFAULT_PORT}", *,
                 token: Optional[str] = None,
                 tls_ca: Union[None, bytes, str, "os.PathLike[str]"] = None,
                 tls_cert: Union[None, bytes, str, "os.PathLike[str]"] = None,
                 tls_key: Union[None, bytes, str, "os.PathLike[str]"] = None,
                 tls_server_name: Optional[str] = None,
                 deadline: float = 10.0, max_attempts: int = 4,
                 max_message_bytes: int = 16 << 20) -> None:
        if not deadline > 0:
            raise ValueError(f"deadline is {deadline}, must be > 0")
        if not 1 <= max_attempts <= 20:
            raise ValueError(f"max_attempts is {max_attempts}, must be 1..20")
        if max_message_bytes < 1 << 16:
            raise ValueError(f"max_message_bytes is {max_message_bytes}, must be >= 65536")
        target, loopback = channel_target(address)
        ca = _pem(tls_ca, "tls_ca")
        cert = _pem(tls_cert, "tls_cert")
        key = _pem(tls_key, "tls_key")
        if (cert is None) != (key is None):
            raise ValueError("tls_cert and tls_key go together (mTLS: both, or neither)")
        if cert is not None and ca is None:
            raise ValueError("a client certificate (mTLS) needs TLS: give tls_ca too")
        if tls_server_name and ca is None:
            raise ValueError("tls_server_name needs TLS (tls_ca)")
        if token is not None:
            if not token or any(not 0x21 <= ord(c) <= 0x7E for c in token):
                raise ValueError("the token must be printable ASCII without spaces")
            if ca is None and not loopback:
                raise ValueError(f"refusing to send a token in plaintext to {address}, which is "
                                 "not a loopback address: use TLS (tls_ca with the site CA)")
        self.address = address
        self._deadline = deadline
        self._max_attempts = max_attempts
        self._metadata = (("authorization", "Bearer " + token),) if token else ()
        options = [("grpc.max_receive_message_length", max_message_bytes),
                   ("grpc.max_send_message_length", max_message_bytes),
                   ("grpc.lb_policy_name", "round_robin"),
                   ("grpc.keepalive_time_ms", 10000),
                   ("grpc.keepalive_timeout_ms", 20000),
                   ("grpc.initial_reconnect_backoff_ms", 100),
                   ("grpc.max_reconnect_backoff_ms", 2000)]
        if ca is None:
            self._channel = grpc.insecure_channel(target, options=options)
        else:
            if tls_server_name:
                options.append(("grpc.ssl_target_name_override", tls_server_name))
            creds = grpc.ssl_channel_credentials(root_certificates=ca, private_key=key,
                                                 certificate_chain=cert)
            self._channel = grpc.secure_channel(target, creds, options=options)
        self._stub = pb_grpc.OdufinderStub(self._channel)
        # The standard health service, without generated code: an empty request, and a
        # response whose field 1 (varint) is the status (1 = SERVING).
        self._health = self._channel.unary_unary(
            "/grpc.health.v1.Health/Check", request_serializer=lambda _: b"",
            response_deserializer=_health_status)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- calls ---------------------------------------------------------------------------------

    def _error(self, e: grpc.RpcError) -> Error:
        code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
        details = e.details() if hasattr(e, "details") else str(e)
        return Error(code, details or code.name, self.address)

    def _once(self, method, request, deadline: Optional[float] = None):
        try:
            return method(request, timeout=deadline or self._deadline, metadata=self._metadata)
        except grpc.RpcError as e:
            raise self._error(e) from None

    def _retried(self, method, request, deadline: Optional[float]):
        budget = deadline or self._deadline
        start = time.monotonic()
        backoff = 0.1
        for attempt in range(1, self._max_attempts + 1):
            left = budget - (time.monotonic() - start)
            try:
                return method(request, timeout=max(left, 0.001), metadata=self._metadata)
            except grpc.RpcError as e:
                err = self._error(e)
                pause = backoff * random.uniform(0.8, 1.2)
                if (err.code not in _RETRYABLE or attempt == self._max_attempts or
                        time.monotonic() - start + pause >= budget):
                    raise err from None
                time.sleep(pause)
                backoff = min(backoff * 2, 2.0)
        raise AssertionError("unreachable")

    def recognize(self, image: ImageLike, *, top_n: int = 0, clusters: bool = True,
                  verify: bool = True, scope: Sequence[str] = (), robot_id: str = "",
                  min_confidence: Optional[float] = None, evidence: bool = False,
                  color: str = "bgr", deadline: Optional[float] = None) -> Recognition:
        """The objects in `image`: JPEG/PNG bytes, a file path, or a uint8 numpy array
        (HxW grey or HxWx3 in `color` order, "bgr" as OpenCV gives it, or "rgb").

        `top_n`: 1..100 answers (0: the server's default, 10). `clusters=False`: no
        over-segmentation (a crop of exactly one object). `verify=False`: no geometric
        verification (no boxes, lower confidences). `scope`: only these labels.
        `min_confidence`: the acceptance threshold of this call, in [0, 1] (None: the
        server's). `evidence=True`: the answer's `evidence` (keypoints, clusters) and each
        verified detection's `matched_keypoints` too.
        """
        if min_confidence is not None and not 0 <= min_confidence <= 1:
            raise ValueError(f"min_confidence is {min_confidence}, must be in [0, 1]")
        if not 0 <= top_n <= 100:
            raise ValueError(f"top_n is {top_n}, must be 0..100")
        if isinstance(scope, str):
            raise TypeError("scope is a str: give a list of labels")
        req = pb.RecognizeRequest(image=image_bytes(image, color), top_n=top_n,
                                  disable_clusters=not clusters, disable_verification=not verify,
                                  scope=[_check_text("scope label", s, 200) for s in scope],
                                  robot_id=_check_text("robot_id", robot_id, 128))
        if min_confidence is not None:
            req.min_confidence = min_confidence
        req.include_evidence = evidence
        t0 = time.monotonic()
        r = self._retried(self._stub.Recognize, req, deadline)
        t = r.times
        return Recognition(
            detections=[_detection(d) for d in r.detections], unknown=r.unknown,
            model_version=r.model_version, num_keypoints=r.num_keypoints,
            num_clusters=r.num_clusters,
            times=StageTimes(t.decode_ms, t.features_ms, t.quantize_ms, t.cluster_ms,
                             t.query_ms, t.verify_ms, t.total_ms),
            round_trip_ms=(time.monotonic() - t0) * 1000,
            evidence=(Evidence(
                keypoints=tuple(Keypoint(k.x, k.y, k.size) for k in r.evidence.keypoints),
                clusters=tuple(tuple(c.keypoints) for c in r.evidence.clusters),
                radius=r.evidence.radius) if r.HasField("evidence") else None))

    def add_view(self, label: str, image: ImageLike, *, request_id: Optional[str] = None,
                 mask: Optional[ImageLike] = None, source: str = "python", robot_id: str = "",
                 color: str = "bgr", deadline: Optional[float] = None) -> AddViewResult:
        """Stores a labelled view (durable when this returns), visible to the next recognize.

        `request_id` makes the call idempotent: the same id with the same label and image
        returns the view stored the first time (`duplicate=True`). Left out, a random one is
        made for this call (kept over its retries). `mask`: an 8-bit PNG of the image's size,
        non-zero pixels ignored (a uint8 array is encoded as one).
        """
        rid = request_id if request_id is not None else str(uuid.uuid4())
        req = pb.AddViewRequest(label=_check_text("label", label, 200),
                                image=image_bytes(image, color),
                                request_id=_check_text("request_id", rid, 128),
                                mask=image_bytes(mask, "rgb") if mask is not None else b"",
                                source=_check_text("source", source, 200),
                                robot_id=_check_text("robot_id", robot_id, 128))
        r = self._retried(self._stub.AddView, req, deadline)
        return AddViewResult(r.view_id, r.object_id, r.duplicate, r.model_version,
                             r.num_keypoints, rid)

    def retrain(self, **options: Union[int, float, bool]) -> Iterator[RetrainProgress]:
        """Starts a retrain now and yields its progress; the last item has phase "done" and
        the new model. Options (each optional; unset keeps the current model's value):
        branching, levels, seed, max_iterations, max_training_descriptors, max_image_side,
        min_image_side, contrast_threshold, max_keypoints, root_sift, upsample_first_octave,
        edge_threshold, extractor (0 = OpenCV's SIFT, 1 = ours), stop_word_fraction,
        idf_refresh_fraction.

        Leaving the loop early stops the progress, not the retrain (cancel_retrain does).
        A retrain already running: Error FAILED_PRECONDITION.
        """
        req = pb.RetrainRequest()
        for name, value in options.items():
            if name in _RETRAIN_TOP:
                setattr(req, name, value)
            elif name in _RETRAIN_FEATURES:
                setattr(req.features, name, value)
            elif name in _RETRAIN_INDEX:
                setattr(req.index, name, value)
            else:
                raise TypeError(f"retrain() got an unknown option {name!r}")
        try:
            call = self._stub.Retrain(req, metadata=self._metadata)
        except grpc.RpcError as e:
            raise self._error(e) from None
        return self._follow(call)

    def _follow(self, call) -> Iterator[RetrainProgress]:
        try:
            for p in call:
                yield _progress(p)
        except grpc.RpcError as e:
            raise self._error(e) from None
        finally:
            call.cancel()  # a no-op once the stream ended

    def cancel_retrain(self) -> bool:
        """True when a running retrain was cancelled, False when none was running."""
        return self._once(self._stub.CancelRetrain, pb.CancelRetrainRequest()).cancelled

    def objects(self) -> List[ObjectInfo]:
        """Every object, by label."""
        return [_object(o) for o in self._once(self._stub.ListObjects,
                                                pb.ListObjectsRequest()).objects]

    def object(self, label: str) -> Tuple[ObjectInfo, List[ViewInfo]]:
        """One object and its views (by view id). Unknown label: Error NOT_FOUND."""
        r = self._once(self._stub.GetObject,
                       pb.GetObjectRequest(label=_check_text("label", label, 200)))
        return _object(r.object), [_view(v) for v in r.views]

    def delete_view(self, view_id: int) -> bool:
        """Deletes a view; True when it was its object's last (the object went with it)."""
        if view_id <= 0:
            raise ValueError(f"view_id is {view_id}, must be > 0")
        return self._once(self._stub.DeleteView,
                          pb.DeleteViewRequest(view_id=view_id)).object_deleted

    def delete_object(self, label: str) -> int:
        """Deletes an object and its views; returns how many views went."""
        return self._once(self._stub.DeleteObject, pb.DeleteObjectRequest(
            label=_check_text("label", label, 200))).views_deleted

    def stats(self) -> Stats:
        r = self._once(self._stub.GetStats, pb.GetStatsRequest())
        return Stats(objects=r.objects, views=r.views, words=r.words,
                     model_version=r.model_version, index_memory_bytes=r.index_memory_bytes,
                     uptime_seconds=r.uptime_seconds, retrain_running=r.retrain_running,
                     retrain_progress=(_progress(r.retrain_progress) if r.retrain_running
                                       else None),
                     recognize_calls=r.recognize_calls, add_view_calls=r.add_view_calls,
                     calls_by_identity=dict(r.calls_by_identity),
                     calls_by_robot=dict(r.calls_by_robot))

    def backup(self, name: str) -> int:
        """Writes a copy of the database as NAME in the server's --backup-dir; its bytes."""
        return self._once(self._stub.Backup,
                          pb.BackupRequest(name=_check_text("name", name, 64))).bytes

    def view_image(self, view_id: int, max_side: int = 0) -> bytes:
        """A stored view's image as JPEG bytes, its longer side at most `max_side` pixels
        (16..4096; 0: 256), e.g. a thumbnail."""
        if max_side != 0 and not 16 <= max_side <= 4096:
            raise ValueError(f"max_side is {max_side}, must be 0 (256) or 16..4096")
        return self._once(self._stub.GetViewImage,
                          pb.GetViewImageRequest(view_id=view_id, max_side=max_side)).jpeg

    def health(self) -> bool:
        """True when the server answers SERVING (False: NOT_SERVING, e.g. draining)."""
        return self._once(self._health, None) == 1


def _health_status(data: bytes) -> int:
    # HealthCheckResponse { ServingStatus status = 1; }: tag 0x08 then a varint.
    if len(data) >= 2 and data[0] == 0x08:
        return data[1] & 0x7F
    return 0  # field absent: UNKNOWN
