"""The Python client against a real odufinder-server on a free loopback port.

The server ($ODU_SERVER_BIN) is started by the test and stopped by it; the catalog is six of
OpenCV's sample images ($ODU_OPENCV_SAMPLES, Debian opencv-doc), box_in_scene.png the query.
Run by ctest (test python_client) with PYTHONPATH at the built package.
"""

import json
import os
import subprocess
import sys
import tempfile
import time
import unittest

import cv2
import grpc
import numpy as np

import odufinder

SERVER = os.environ.get("ODU_SERVER_BIN", "")
SAMPLES = os.environ.get("ODU_OPENCV_SAMPLES", "/usr/share/doc/opencv-doc/examples/data")
CATALOG = ["graf1.png", "box.png", "baboon.jpg", "building.jpg", "starry_night.jpg", "leuvenA.jpg"]
EXAMPLE = os.path.join(os.path.dirname(__file__), "..", "examples", "recognize_rois.py")


def sample(name):
    return os.path.join(SAMPLES, name)


class Server:
    """odufinder-server on 127.0.0.1:0 with a fresh database; `address` once it serves."""

    def __init__(self, work, *extra):
        self.log = open(os.path.join(work, "server.log"), "ab")
        port_file = os.path.join(work, "port")
        self.proc = subprocess.Popen(
            [SERVER, "--listen", "127.0.0.1:0", "--db", os.path.join(work, "lib.db"),
             "--port-file", port_file, "--branching", "8", "--levels", "4",
             "--max-keypoints", "600", "--upsample-first-octave", "false",
             "--calibration-queries", "40", *extra], stdout=self.log, stderr=self.log)
        for _ in range(300):
            if os.path.exists(port_file) and os.path.getsize(port_file) > 0:
                break
            if self.proc.poll() is not None:
                raise RuntimeError(f"odufinder-server exited {self.proc.returncode}")
            time.sleep(0.1)
        else:
            self.stop()
            raise RuntimeError("odufinder-server did not start in 30 s")
        with open(port_file) as f:
            self.address = "127.0.0.1:" + f.read().strip()

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


class ChannelTargetTest(unittest.TestCase):
    def test_addresses(self):
        self.assertEqual(odufinder.channel_target("robot-hub"), ("robot-hub:50051", False))
        self.assertEqual(odufinder.channel_target("localhost:7"), ("localhost:7", True))
        self.assertEqual(odufinder.channel_target("[::1]"), ("[::1]:50051", True))
        self.assertEqual(odufinder.channel_target("127.0.0.1:5,127.0.0.2:6"),
                         ("ipv4:127.0.0.1:5,127.0.0.2:6", True))
        self.assertEqual(odufinder.channel_target("dns:///lib.site:50051"),
                         ("dns:///lib.site:50051", False))
        for bad in ["", "host:0", "host:http", "a:1,,b:2", "[::1", "127.0.0.1:5,[::1]:6"]:
            with self.assertRaises(ValueError, msg=bad):
                odufinder.channel_target(bad)

    def test_refusals_before_any_call(self):
        with self.assertRaisesRegex(ValueError, "plaintext to 10.1.2.3:50051"):
            odufinder.Client("10.1.2.3:50051", token="abc")
        with self.assertRaisesRegex(ValueError, "printable ASCII"):
            odufinder.Client("localhost", token="a b")
        with self.assertRaisesRegex(ValueError, "tls_ca 'no/such.pem'"):
            odufinder.Client("localhost", tls_ca="no/such.pem")
        with self.assertRaisesRegex(ValueError, "deadline is 0"):
            odufinder.Client("localhost", deadline=0)

    def test_png_of_an_array_is_lossless(self):
        img = cv2.imread(sample("baboon.jpg"))
        for a in [img, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)]:
            back = cv2.imdecode(np.frombuffer(odufinder.encode_png(a), np.uint8),
                                cv2.IMREAD_UNCHANGED)
            self.assertTrue(np.array_equal(back, a))
        rgb = odufinder.encode_png(img[:, :, ::-1], color="rgb")
        self.assertTrue(np.array_equal(cv2.imdecode(np.frombuffer(rgb, np.uint8), 1), img))
        with self.assertRaisesRegex(ValueError, "dtype float32"):
            odufinder.encode_png(np.zeros((4, 4), np.float32))
        with self.assertRaisesRegex(ValueError, "shape"):
            odufinder.encode_png(np.zeros((4, 4, 2), np.uint8))


@unittest.skipIf(not SERVER, "ODU_SERVER_BIN is not set (run through ctest)")
class ServerTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.work = tempfile.mkdtemp(prefix="odu-python-")
        cls.server = Server(cls.work)
        cls.client = odufinder.Client(cls.server.address, deadline=60)
        cls.added = [cls.client.add_view(os.path.splitext(n)[0], sample(n), source="catalog",
                                         request_id="catalog-" + n) for n in CATALOG]
        cls.progress = list(cls.client.retrain())

    @classmethod
    def tearDownClass(cls):
        cls.client.close()
        cls.server.stop()
        subprocess.run(["rm", "-rf", cls.work], check=False)

    def test_retrain_yields_progress_then_the_model(self):
        phases = [p.phase for p in self.progress]
        self.assertIn("tree", phases)
        self.assertIn("index", phases)
        self.assertEqual(phases[-1], "done")
        model = self.progress[-1].model
        self.assertIsNotNone(model)
        self.assertEqual((model.views, model.objects, model.branching, model.levels),
                         (6, 6, 8, 4))
        self.assertEqual(len(model.sha256), 64)
        self.assertTrue(all(p.model is None for p in self.progress[:-1]))

    def test_recognize_a_path_bytes_and_arrays_alike(self):
        by_path = self.client.recognize(sample("box_in_scene.png"))
        self.assertFalse(by_path.unknown)
        self.assertEqual(by_path.best.label, "box")
        self.assertTrue(by_path.best.accepted)
        self.assertEqual(by_path.model_version, 1)
        with open(sample("box_in_scene.png"), "rb") as f:
            by_bytes = self.client.recognize(f.read())
        bgr = cv2.imread(sample("box_in_scene.png"))
        grey = cv2.imread(sample("box_in_scene.png"), cv2.IMREAD_GRAYSCALE)
        by_bgr = self.client.recognize(bgr)
        by_rgb = self.client.recognize(bgr[:, :, ::-1].copy(), color="rgb")
        by_grey = self.client.recognize(grey)
        for r in (by_bytes, by_bgr, by_rgb, by_grey):
            self.assertEqual(r.best.label, "box")
            self.assertEqual(r.num_keypoints, by_path.num_keypoints)  # the same pixels

    def test_outline_is_the_views_corners_and_holds_the_box(self):
        d = self.client.recognize(sample("box_in_scene.png")).best
        self.assertIsNotNone(d.box)
        self.assertIsNotNone(d.outline)
        self.assertEqual(len(d.outline), 4)
        quad = np.array([[p.x, p.y] for p in d.outline], np.float32)
        centre = (d.box.x + d.box.width / 2, d.box.y + d.box.height / 2)
        self.assertGreater(cv2.pointPolygonTest(quad, centre, False), 0, (quad, d.box))
        # The box bounds the matched points, the outline the whole package: it is the larger.
        self.assertGreater(cv2.contourArea(quad), 0.9 * d.box.width * d.box.height)
        h, w = cv2.imread(sample("box_in_scene.png")).shape[:2]
        self.assertTrue(all(-w <= p.x <= 2 * w and -h <= p.y <= 2 * h for p in d.outline))

    def test_evidence_and_thumbnails_when_asked(self):
        plain = self.client.recognize(sample("box_in_scene.png"))
        self.assertIsNone(plain.evidence)
        self.assertEqual(plain.best.matched_keypoints, ())
        r = self.client.recognize(sample("box_in_scene.png"), evidence=True)
        e = r.evidence
        self.assertEqual(len(e.keypoints), r.num_keypoints)
        self.assertEqual(len(e.clusters), r.num_clusters)
        self.assertGreater(e.radius, 0)
        d = r.best
        self.assertEqual(len(d.matched_keypoints), d.inliers)
        for k in d.matched_keypoints:
            p = e.keypoints[k]
            self.assertTrue(d.box.x - 1 <= p.x <= d.box.x + d.box.width + 1)
            self.assertTrue(d.box.y - 1 <= p.y <= d.box.y + d.box.height + 1)
        jpeg = self.client.view_image(d.view_id, max_side=100)
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        self.assertEqual(max(img.shape[:2]), 100)
        with self.assertRaisesRegex(ValueError, "max_side is 8"):
            self.client.view_image(d.view_id, max_side=8)
        with self.assertRaises(odufinder.Error) as e:
            self.client.view_image(987654)
        self.assertEqual(e.exception.code, grpc.StatusCode.NOT_FOUND)

    def test_per_request_switches_reach_the_server(self):
        r = self.client.recognize(sample("box_in_scene.png"), verify=False, clusters=False,
                                  top_n=2)
        self.assertLessEqual(len(r.detections), 2)
        self.assertEqual(r.num_clusters, 0)
        self.assertTrue(all(d.box is None and d.outline is None and d.inliers == 0
                            for d in r.detections))
        strict = self.client.recognize(sample("box_in_scene.png"), min_confidence=1.0)
        self.assertTrue(strict.unknown)  # the same evidence, a threshold it cannot reach
        self.assertEqual(strict.detections[0].label, "box")
        with self.assertRaisesRegex(ValueError, "min_confidence is 1.5"):
            self.client.recognize(sample("box_in_scene.png"), min_confidence=1.5)
        scoped = self.client.recognize(sample("box_in_scene.png"), scope=["graf1", "baboon"])
        self.assertTrue(all(d.label in ("graf1", "baboon") for d in scoped.detections))
        self.assertNotEqual(scoped.best and scoped.best.label, "box")

    def test_an_object_not_in_the_catalog_is_unknown(self):
        r = self.client.recognize(sample("fruits.jpg"))
        self.assertTrue(r.unknown, r.detections[:1])
        self.assertIsNone(r.best)

    def test_add_view_is_idempotent_per_request_id(self):
        again = self.client.add_view("box", sample("box.png"), request_id="catalog-box.png",
                                     source="catalog")
        self.assertTrue(again.duplicate)
        self.assertEqual(again.view_id, self.added[1].view_id)
        with self.assertRaises(odufinder.Error) as e:
            self.client.add_view("graf1", sample("box.png"), request_id="catalog-box.png")
        self.assertEqual(e.exception.code.name, "ALREADY_EXISTS")

    def test_a_view_added_now_is_found_by_the_next_recognize_then_deleted(self):
        added = self.client.add_view("messi", sample("messi5.jpg"), robot_id="py-7")
        self.assertFalse(added.duplicate)
        self.assertEqual(added.model_version, 1)
        self.assertGreater(added.num_keypoints, 0)
        r = self.client.recognize(sample("messi5.jpg"))
        self.assertEqual(r.best.label, "messi")
        info, views = self.client.object("messi")
        self.assertEqual((info.label, info.num_views), ("messi", 1))
        self.assertEqual((views[0].view_id, views[0].source, views[0].robot_id),
                         (added.view_id, "python", "py-7"))
        self.assertTrue(self.client.delete_view(added.view_id))
        with self.assertRaises(odufinder.Error) as e:
            self.client.object("messi")
        self.assertEqual(e.exception.code.name, "NOT_FOUND")
        self.assertIn("messi", e.exception.message)

    def test_objects_stats_health(self):
        labels = [o.label for o in self.client.objects()]
        for n in CATALOG:
            self.assertIn(os.path.splitext(n)[0], labels)
        s = self.client.stats()
        self.assertGreaterEqual(s.objects, 6)
        self.assertEqual(s.model_version, 1)
        self.assertGreater(s.words, 0)
        self.assertFalse(s.retrain_running)
        self.assertIsNone(s.retrain_progress)
        self.assertGreater(s.recognize_calls + s.add_view_calls, 0)
        self.assertIn("anonymous", s.calls_by_identity)
        self.client.recognize(sample("box.png"), robot_id="py-stats")
        self.client.recognize(sample("box.png"), robot_id="py-stats")
        self.assertEqual(self.client.stats().calls_by_robot.get("py-stats"), 2)
        self.assertTrue(self.client.health())

    def test_bad_input_is_a_clear_error(self):
        with self.assertRaises(odufinder.Error) as e:
            self.client.recognize(b"not an image at all")
        self.assertEqual(e.exception.code.name, "INVALID_ARGUMENT")
        self.assertIn(self.server.address, str(e.exception))
        with self.assertRaises(odufinder.Error) as e:
            self.client.recognize(sample("box.png"), scope=["no such label"])
        self.assertEqual(e.exception.code.name, "INVALID_ARGUMENT")
        self.assertIn("no such label", e.exception.message)
        # The server checks what a client library did not: a threshold outside [0, 1].
        from odufinder.v1 import odufinder_pb2 as pb
        import grpc
        with open(sample("box.png"), "rb") as f:
            raw = pb.RecognizeRequest(image=f.read(), min_confidence=2)
        with self.assertRaises(grpc.RpcError) as e:
            self.client._stub.Recognize(raw, timeout=30)
        self.assertEqual(e.exception.code(), grpc.StatusCode.INVALID_ARGUMENT)
        self.assertIn("min_confidence is 2", e.exception.details())
        with self.assertRaisesRegex(ValueError, "top_n is 101"):
            self.client.recognize(sample("box.png"), top_n=101)
        with self.assertRaisesRegex(TypeError, "unknown option 'levls'"):
            self.client.retrain(levls=3)
        with self.assertRaisesRegex(TypeError, "give bytes, a path or a numpy array"):
            self.client.recognize(12)
        with self.assertRaisesRegex(ValueError, "view_id is 0"):
            self.client.delete_view(0)

    def test_example_recognizes_the_rois_of_a_frame(self):
        # A frame with two catalog objects on a plain background, and the ROIs `odufinder rois
        # --json` would print for it.
        frame = np.full((700, 1100, 3), 200, np.uint8)
        box = cv2.imread(sample("box.png"))
        graf = cv2.resize(cv2.imread(sample("graf1.png")), (400, 320))
        frame[40:40 + box.shape[0], 30:30 + box.shape[1]] = box
        frame[300:620, 600:1000] = graf
        frame_path = os.path.join(self.work, "frame.png")
        cv2.imwrite(frame_path, frame)
        rois = {"rois": [{"x": 20, "y": 30, "width": box.shape[1] + 20,
                          "height": box.shape[0] + 20},
                         {"x": 590, "y": 290, "width": 420, "height": 340}]}
        rois_path = os.path.join(self.work, "rois.json")
        with open(rois_path, "w") as f:
            json.dump(rois, f)
        out = subprocess.run([sys.executable, EXAMPLE, frame_path, rois_path,
                              "--server", self.server.address, "--json"],
                             capture_output=True, text=True, timeout=120)
        self.assertEqual(out.returncode, 0, out.stderr)
        answers = json.loads(out.stdout)
        self.assertEqual([a["label"] for a in answers], ["box", "graf1"])


@unittest.skipIf(not SERVER, "ODU_SERVER_BIN is not set (run through ctest)")
class RobotCountTest(unittest.TestCase):
    def test_calls_are_counted_per_robot_id_and_bounded(self):
        # Calls are counted when admitted, whatever they answer (here: no model yet): 1 100
        # robots send one call each; the statistics name at most 1 000 of them.
        work = tempfile.mkdtemp(prefix="odu-python-")
        server = Server(work)
        try:
            with odufinder.Client(server.address) as c:
                for i in range(1100):
                    with self.assertRaises(odufinder.Error) as e:
                        c.recognize(sample("box.png"), robot_id=f"bulk-{i}")
                    self.assertEqual(e.exception.code.name, "FAILED_PRECONDITION")
                robots = c.stats().calls_by_robot
        finally:
            server.stop()
            subprocess.run(["rm", "-rf", work], check=False)
        self.assertEqual(len(robots), 1001)
        self.assertEqual(robots["bulk-0"], 1)
        self.assertEqual(robots["(other robots)"], 100)


if __name__ == "__main__":
    unittest.main()
