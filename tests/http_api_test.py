"""The HTTP/JSON API (odufinder-server --http-listen; docs/HTTP.md) against a real server.

Servers are started on free loopback ports by the tests and stopped by them: one open (no
tokens), one with TLS and a tokens file. The catalog is six of OpenCV's sample images
($ODU_OPENCV_SAMPLES, Debian opencv-doc); box_in_scene.png is the query. Only the standard
library and Debian's python3-opencv (run with /usr/bin/python3).
"""

import http.client
import json
import os
import ssl
import subprocess
import tempfile
import time
import unittest
import urllib.parse

import cv2
import numpy as np

SERVER = os.environ.get("ODU_SERVER_BIN", "")
CLI = os.environ.get("ODU_CLI_BIN", "")
SOURCE = os.environ.get("ODU_SOURCE_DIR", "")
SAMPLES = os.environ.get("ODU_OPENCV_SAMPLES", "/usr/share/doc/opencv-doc/examples/data")
CATALOG = ["graf1.png", "box.png", "baboon.jpg", "building.jpg", "starry_night.jpg", "leuvenA.jpg"]


def sample(name):
    return os.path.join(SAMPLES, name)


def read(path):
    with open(path, "rb") as f:
        return f.read()


def wait_for_file(path, proc, what):
    for _ in range(300):
        if os.path.exists(path) and os.path.getsize(path) > 0:
            with open(path) as f:
                return int(f.read().strip())
        if proc.poll() is not None:
            raise RuntimeError(f"odufinder-server exited {proc.returncode} before {what}")
        time.sleep(0.1)
    raise RuntimeError(f"odufinder-server wrote no {what} in 30 s")


class Server:
    """odufinder-server with gRPC and HTTP on free loopback ports and a fresh database."""

    def __init__(self, work, *extra):
        self.work = work
        self.log_path = os.path.join(work, "server.log")
        self.log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [SERVER, "--listen", "127.0.0.1:0", "--db", os.path.join(work, "lib.db"),
             "--port-file", os.path.join(work, "port"), "--http-listen", "127.0.0.1:0",
             "--http-port-file", os.path.join(work, "http-port"), "--branching", "8",
             "--levels", "4", "--max-keypoints", "600", "--upsample-first-octave", "false",
             "--calibration-queries", "40", *extra], stdout=self.log, stderr=self.log)
        try:
            self.grpc_port = wait_for_file(os.path.join(work, "port"), self.proc, "its port")
            self.http_port = wait_for_file(os.path.join(work, "http-port"), self.proc,
                                           "its HTTP port")
        except RuntimeError:
            self.stop()
            raise

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


class Http:
    """One request at a time to the server's HTTP port: (status, headers, body, json or None)."""

    def __init__(self, port, tls_ca=None, token=None, cert=None):
        self.port, self.tls_ca, self.token, self.cert = port, tls_ca, token, cert

    def request(self, method, path, body=None, headers=None, token=None):
        if self.tls_ca:
            ctx = ssl.create_default_context(cafile=self.tls_ca)
            if self.cert:  # (certificate, key) files: mTLS
                ctx.load_cert_chain(*self.cert)
            conn = http.client.HTTPSConnection("localhost", self.port, context=ctx, timeout=60)
        else:
            conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
        h = dict(headers or {})
        tok = token if token is not None else self.token
        if tok:
            h["Authorization"] = "Bearer " + tok
        try:
            conn.request(method, path, body=body, headers=h)
            res = conn.getresponse()
            data = res.read()
            doc = None
            if res.getheader("Content-Type", "").startswith("application/json"):
                doc = json.loads(data)
            return res.status, res, data, doc
        finally:
            conn.close()

    def image(self, method, path, image_bytes, **kw):
        return self.request(method, path, body=image_bytes,
                            headers={"Content-Type": "application/octet-stream"}, **kw)

    def post_json(self, path, doc, **kw):
        return self.request("POST", path, body=json.dumps(doc),
                            headers={"Content-Type": "application/json"}, **kw)


def add_catalog(api):
    for name in CATALOG:
        label = os.path.splitext(name)[0]
        status, _, _, doc = api.image(
            "POST", "/v1/views?label=" + label + "&source=" + urllib.parse.quote(name),
            read(sample(name)))
        assert status == 201, (status, doc)


def retrain_and_wait(api):
    status, _, _, doc = api.post_json("/v1/retrain", {})
    assert status == 202 and doc["started"], (status, doc)
    phases = set()
    for _ in range(1200):
        status, _, _, doc = api.request("GET", "/v1/retrain")
        assert status == 200, (status, doc)
        if doc["running"]:
            phases.add(doc["progress"]["phase"])
        elif doc["model_version"] > 0:
            return doc, phases
        time.sleep(0.1)
    raise AssertionError("the retrain did not end in 120 s")


class OpenServerTest(unittest.TestCase):
    """No tokens: the loopback default, every caller is admin."""

    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.server = Server(cls.tmp.name)
        cls.api = Http(cls.server.http_port)
        add_catalog(cls.api)
        cls.model, cls.phases = retrain_and_wait(cls.api)

    @classmethod
    def tearDownClass(cls):
        cls.server.stop()
        cls.tmp.cleanup()

    def test_retrain_reported_progress_and_a_model(self):
        self.assertGreaterEqual(self.model["model_version"], 1)
        self.assertTrue(self.phases, "no progress was seen while the retrain ran")

    def test_the_page_and_its_script_are_served_with_a_content_security_policy(self):
        status, res, body, _ = self.api.request("GET", "/")
        self.assertEqual(status, 200)
        self.assertTrue(res.getheader("Content-Type").startswith("text/html"))
        self.assertIn(b"<title>odufinder</title>", body)
        self.assertIn("default-src 'self'", res.getheader("Content-Security-Policy"))
        status, res, body, _ = self.api.request("GET", "/app.js")
        self.assertEqual(status, 200)
        self.assertIn(b"/v1/recognize", body)

    def test_recognize_answers_the_clis_json(self):
        status, _, _, doc = self.api.image("POST", "/v1/recognize?name=box_in_scene.png",
                                           read(sample("box_in_scene.png")))
        self.assertEqual(status, 200, doc)
        self.assertFalse(doc["unknown"])
        best = doc["objects"][0]
        self.assertEqual(best["label"], "box")
        self.assertTrue(best["accepted"])
        self.assertEqual(len(best["outline"]), 4)
        self.assertEqual(doc["image"], "box_in_scene.png")
        self.assertNotIn("evidence", doc)
        # The same schema as `odufinder recognize --server ... --json` (an array of these).
        out = subprocess.run([CLI, "recognize", "--server", f"127.0.0.1:{self.server.grpc_port}",
                              "--json", sample("box_in_scene.png")],
                             check=True, capture_output=True, text=True).stdout
        cli = json.loads(out)
        self.assertIsInstance(cli, list)
        self.assertEqual(len(cli), 1)
        self.assertEqual(set(cli[0]), set(doc))
        self.assertEqual(set(cli[0]["objects"][0]), set(best))
        self.assertEqual(set(cli[0]["times_ms"]), set(doc["times_ms"]))
        self.assertEqual(cli[0]["objects"][0]["label"], "box")

    def test_evidence_when_asked(self):
        status, _, _, doc = self.api.image("POST", "/v1/recognize?evidence=1",
                                           read(sample("box_in_scene.png")))
        self.assertEqual(status, 200, doc)
        ev = doc["evidence"]
        self.assertEqual(len(ev["keypoints"]), doc["keypoints"])
        self.assertEqual(len(ev["clusters"]), doc["clusters"])
        self.assertGreater(ev["radius"], 0)
        best = doc["objects"][0]
        matched = best["matched_keypoints"]
        self.assertEqual(len(matched), best["inliers"])
        box = best["box"]
        for k in matched:
            x, y, _ = ev["keypoints"][k]
            # The box bounds the matched keypoints.
            self.assertTrue(box["x"] - 1 <= x <= box["x"] + box["width"] + 1, (x, box))
            self.assertTrue(box["y"] - 1 <= y <= box["y"] + box["height"] + 1, (y, box))
        for c in ev["clusters"]:
            for k in c:
                self.assertLess(k, len(ev["keypoints"]))

    def test_per_request_switches(self):
        status, _, _, doc = self.api.image("POST", "/v1/recognize?verify=0&clusters=0&top_n=2",
                                           read(sample("box_in_scene.png")))
        self.assertEqual(status, 200, doc)
        self.assertLessEqual(len(doc["objects"]), 2)
        self.assertEqual(doc["clusters"], 0)
        self.assertNotIn("box", doc["objects"][0])  # not verified: no box
        status, _, _, doc = self.api.image("POST", "/v1/recognize?min_confidence=1",
                                           read(sample("box_in_scene.png")))
        self.assertEqual(status, 200, doc)
        self.assertTrue(doc["unknown"])

    def test_objects_views_and_thumbnails(self):
        status, _, _, objects = self.api.request("GET", "/v1/objects")
        self.assertEqual(status, 200)
        labels = {o["label"] for o in objects}
        self.assertTrue({os.path.splitext(n)[0] for n in CATALOG} <= labels, labels)
        status, _, _, doc = self.api.request("GET", "/v1/objects/box")
        self.assertEqual(status, 200, doc)
        self.assertEqual(doc["object"]["label"], "box")
        view = doc["views"][0]
        self.assertEqual(view["source"], "box.png")
        status, res, body, _ = self.api.request("GET", f"/v1/views/{view['view_id']}/image?max_side=64")
        self.assertEqual(status, 200)
        self.assertEqual(res.getheader("Content-Type"), "image/jpeg")
        img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
        self.assertEqual(max(img.shape[:2]), 64)
        stored = cv2.imread(sample("box.png"))
        self.assertEqual(res.getheader("X-Stored-Size"), f"{stored.shape[1]}x{stored.shape[0]}")
        status, _, _, stats = self.api.request("GET", "/v1/stats")
        self.assertEqual(status, 200)
        self.assertGreaterEqual(stats["views"], len(CATALOG))
        self.assertIn("retrain_progress", stats)
        status, _, _, health = self.api.request("GET", "/healthz")
        self.assertEqual((status, health), (200, {"serving": True}))

    def test_add_then_delete_a_view_and_an_object(self):
        img = read(sample("box_in_scene.png"))
        status, _, _, a = self.api.image("POST", "/v1/views?label=scratch&request_id=r-1", img)
        self.assertEqual(status, 201, a)
        status, _, _, again = self.api.image("POST", "/v1/views?label=scratch&request_id=r-1", img)
        self.assertEqual(status, 200, again)
        self.assertTrue(again["duplicate"])
        self.assertEqual(again["view_id"], a["view_id"])
        status, _, _, b = self.api.image("POST", "/v1/views?label=scratch", read(sample("box.png")))
        self.assertEqual(status, 201, b)
        status, _, _, d = self.api.request("DELETE", f"/v1/views/{a['view_id']}")
        self.assertEqual((status, d), (200, {"deleted": a["view_id"], "object_deleted": False}))
        status, _, _, d = self.api.request("DELETE", "/v1/objects/scratch")
        self.assertEqual((status, d), (200, {"views_deleted": 1}))
        status, _, _, d = self.api.request("GET", "/v1/objects/scratch")
        self.assertEqual(status, 404)
        self.assertEqual(d["error"]["code"], "NOT_FOUND")

    def assertError(self, reply, status, code, *words):
        got_status, _, _, doc = reply
        self.assertEqual(got_status, status, doc)
        self.assertEqual(doc["error"]["code"], code, doc)
        for w in words:
            self.assertIn(w, doc["error"]["message"])

    def test_bad_requests_are_clear_errors(self):
        img = read(sample("box_in_scene.png"))
        api = self.api
        self.assertError(api.request("GET", "/v1/nothing"), 404, "NOT_FOUND", "/v1/nothing")
        self.assertError(api.image("POST", "/v1/recognize?top_n=0", img), 400,
                         "INVALID_ARGUMENT", "top_n is 0")
        self.assertError(api.image("POST", "/v1/recognize?top_n=abc", img), 400,
                         "INVALID_ARGUMENT", "top_n")
        self.assertError(api.image("POST", "/v1/recognize?min_confidence=2", img), 400,
                         "INVALID_ARGUMENT", "min_confidence is 2")
        self.assertError(api.image("POST", "/v1/recognize?evidence=maybe", img), 400,
                         "INVALID_ARGUMENT", "evidence")
        self.assertError(api.image("POST", "/v1/recognize", b"not an image"), 400,
                         "INVALID_ARGUMENT")
        self.assertError(api.request("POST", "/v1/recognize", body=img,
                                     headers={"Content-Type": "text/plain"}), 400,
                         "INVALID_ARGUMENT", "text/plain")
        self.assertError(api.request("POST", "/v1/retrain", body="{}"), 400, "INVALID_ARGUMENT",
                         "application/json")
        self.assertError(api.post_json("/v1/retrain", {"branchng": 3}), 400, "INVALID_ARGUMENT",
                         "branchng")
        self.assertError(api.post_json("/v1/retrain", {"branching": "ten"}), 400,
                         "INVALID_ARGUMENT", "branching")
        self.assertError(api.post_json("/v1/retrain", {"branching": 1}), 400,
                         "INVALID_ARGUMENT", "branching")
        self.assertError(api.image("POST", "/v1/views", img), 400, "INVALID_ARGUMENT", "label")
        self.assertError(api.request("GET", "/v1/views/abc/image"), 400, "INVALID_ARGUMENT",
                         "abc")
        self.assertError(api.request("GET", "/v1/views/999999/image"), 404, "NOT_FOUND")
        self.assertError(api.request("GET", "/v1/views/1/image?max_side=8"), 400,
                         "INVALID_ARGUMENT", "max_side is 8")
        self.assertError(api.request("DELETE", "/v1/views/0"), 400, "INVALID_ARGUMENT",
                         "view_id is 0")
        # A malformed token is refused even where none is needed.
        self.assertError(api.request("GET", "/v1/stats", headers={"Authorization": "Basic x"}),
                         401, "UNAUTHENTICATED", "Bearer")

    def test_other_sites_cannot_drive_it_from_a_browser(self):
        self.assertError(self.api.request("DELETE", "/v1/objects/box",
                                          headers={"Origin": "http://evil.example"}),
                         403, "PERMISSION_DENIED", "evil.example")
        self.assertError(self.api.request("GET", "/v1/objects",
                                          headers={"Host": "evil.example:80"}),
                         403, "PERMISSION_DENIED", "loopback")
        # The page's own origin passes.
        status, _, _, _ = self.api.request(
            "GET", "/v1/objects", headers={"Origin": f"http://127.0.0.1:{self.server.http_port}"})
        self.assertEqual(status, 200)
        # No CORS grant is ever made.
        status, res, _, _ = self.api.request("OPTIONS", "/v1/objects/box",
                                             headers={"Origin": "http://evil.example",
                                                      "Access-Control-Request-Method": "DELETE"})
        self.assertIsNone(res.getheader("Access-Control-Allow-Origin"))
        status, _, _, _ = self.api.request("GET", "/v1/objects/box")
        self.assertEqual(status, 200)


class TrustedServerTest(unittest.TestCase):
    """HTTPS with the gRPC listener's certificate, and its tokens file."""

    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        d = cls.tmp.name
        subprocess.run(["bash", os.path.join(SOURCE, "scripts", "make-certs.sh"), d + "/pki"],
                       check=True, capture_output=True)
        cls.tokens = {}
        lines = ""
        for role in ["reader", "robot", "admin"]:
            out = subprocess.run([CLI, "token", "new", "--name", role + "-1", "--role", role],
                                 check=True, capture_output=True, text=True).stdout
            token, line = out.split("\n", 1)
            cls.tokens[role] = token
            lines += line
        with open(d + "/tokens.tsv", "w") as f:
            f.write(lines)
        cls.server = Server(d, "--tls-cert", d + "/pki/server.pem", "--tls-key",
                            d + "/pki/server.key", "--auth-tokens", d + "/tokens.tsv",
                            "--max-message-bytes", "200000")
        cls.ca = d + "/pki/ca.pem"

    @classmethod
    def tearDownClass(cls):
        cls.server.stop()
        cls.tmp.cleanup()

    def api(self, role=None):
        return Http(self.server.http_port, tls_ca=self.ca,
                    token=self.tokens[role] if role else None)

    def test_roles_are_those_of_grpc(self):
        status, res, _, doc = self.api().request("GET", "/v1/objects")
        self.assertEqual(status, 401, doc)
        self.assertEqual(doc["error"]["code"], "UNAUTHENTICATED")
        self.assertEqual(res.getheader("WWW-Authenticate"), "Bearer")
        status, _, _, doc = self.api().request("GET", "/v1/objects", token="odu_not-a-token")
        self.assertEqual(status, 401, doc)
        self.assertIn("not in the server's tokens file", doc["error"]["message"])
        status, _, _, doc = self.api().request("GET", "/v1/objects",
                                               headers={"Authorization": "Bearer a\x7fb"})
        self.assertEqual(status, 401, doc)
        status, _, _, doc = self.api("reader").request("GET", "/v1/objects")
        self.assertEqual((status, doc), (200, []))
        img = read(sample("box.png"))
        status, _, _, doc = self.api("reader").image("POST", "/v1/views?label=box", img)
        self.assertEqual(status, 403, doc)
        self.assertIn("AddView needs role robot", doc["error"]["message"])
        status, _, _, doc = self.api("robot").image("POST", "/v1/views?label=box", img)
        self.assertEqual(status, 201, doc)
        status, _, _, doc = self.api("robot").request("DELETE", f"/v1/views/{doc['view_id']}")
        self.assertEqual(status, 403, doc)
        self.assertIn("DeleteView needs role admin", doc["error"]["message"])
        status, _, _, doc = self.api("admin").post_json("/v1/retrain/cancel", {})
        self.assertEqual((status, doc), (200, {"cancelled": False}))
        # The page itself is public (it holds no data; its calls need the token).
        status, _, _, _ = self.api().request("GET", "/")
        self.assertEqual(status, 200)

    def test_plain_http_to_the_https_port_fails(self):
        conn = http.client.HTTPConnection("127.0.0.1", self.server.http_port, timeout=10)
        with self.assertRaises((http.client.HTTPException, OSError)):
            conn.request("GET", "/v1/stats")
            conn.getresponse().read()
        conn.close()

    def test_a_body_over_the_message_limit_is_413(self):
        status, _, _, doc = self.api("robot").image("POST", "/v1/views?label=big",
                                                    b"\xff" * 300000)
        self.assertEqual(status, 413, doc)
        self.assertIn("--max-message-bytes", doc["error"]["message"])


class CertificateRotationTest(unittest.TestCase):
    def test_a_rotated_certificate_serves_the_next_connection(self):
        with tempfile.TemporaryDirectory() as d:
            make = os.path.join(SOURCE, "scripts", "make-certs.sh")
            for site in ("old", "new"):
                subprocess.run(["bash", make, f"{d}/{site}"], check=True, capture_output=True)
            os.makedirs(d + "/live")

            def install(site, name):  # through a rename, as a mounted secret changes
                with open(f"{d}/{site}/{name}", "rb") as src:
                    data = src.read()
                with open(f"{d}/live/{name}.tmp", "wb") as dst:
                    dst.write(data)
                os.replace(f"{d}/live/{name}.tmp", f"{d}/live/{name}")

            def health(site):
                return Http(server.http_port, tls_ca=f"{d}/{site}/ca.pem").request(
                    "GET", "/healthz")[0]

            install("old", "server.pem")
            install("old", "server.key")
            server = Server(d, "--tls-cert", d + "/live/server.pem", "--tls-key",
                            d + "/live/server.key", "--tls-reload-seconds", "1")
            try:
                self.assertEqual(health("old"), 200)
                # A half-written rotation (the new certificate, the old key): the old set stays.
                install("new", "server.pem")
                time.sleep(1.5)
                self.assertEqual(health("old"), 200)
                install("new", "server.key")
                time.sleep(1.5)
                self.assertEqual(health("new"), 200)
                with self.assertRaises(ssl.SSLError):
                    health("old")
            finally:
                server.stop()


class ClientCertificateTest(unittest.TestCase):
    """HTTPS with --tls-client-ca: the verified certificate's name is an identity, as over gRPC."""

    def test_the_certificate_is_the_identity_and_a_token_decides_over_it(self):
        with tempfile.TemporaryDirectory() as d:
            subprocess.run(["bash", os.path.join(SOURCE, "scripts", "make-certs.sh"), d + "/pki",
                            "--client", "cam-1", "--client", "stranger"],
                           check=True, capture_output=True)
            out = subprocess.run([CLI, "token", "new", "--name", "admin-1", "--role", "admin"],
                                 check=True, capture_output=True, text=True).stdout
            admin, line = out.split("\n", 1)
            with open(d + "/tokens.tsv", "w") as f:
                f.write(line + "cam-1\trobot\tx509\n")
            pki = d + "/pki"
            server = Server(d, "--tls-cert", pki + "/server.pem", "--tls-key", pki + "/server.key",
                            "--tls-client-ca", pki + "/ca.pem", "--auth-tokens", d + "/tokens.tsv")
            try:
                def api(client, token=None):
                    cert = (f"{pki}/client-{client}.pem", f"{pki}/client-{client}.key")
                    return Http(server.http_port, tls_ca=pki + "/ca.pem", token=token, cert=cert)
                status, _, _, doc = api("cam-1").request("GET", "/v1/objects")
                self.assertEqual((status, doc), (200, []))
                status, _, _, doc = api("cam-1").image("POST", "/v1/views?label=box",
                                                       read(sample("box.png")))
                self.assertEqual(status, 201, doc)
                view = doc["view_id"]
                status, _, _, doc = api("cam-1").request("DELETE", f"/v1/views/{view}")
                self.assertEqual(status, 403, doc)
                self.assertIn("DeleteView needs role admin; cam-1 has role robot",
                              doc["error"]["message"])
                status, _, _, doc = api("cam-1", admin).request("DELETE", f"/v1/views/{view}")
                self.assertEqual(status, 200, doc)
                # Signed by the site CA, but not in the tokens file: no identity.
                status, _, _, doc = api("stranger").request("GET", "/v1/objects")
                self.assertEqual(status, 401, doc)
                self.assertIn("stranger", doc["error"]["message"])
                # No certificate at all: the handshake fails.
                with self.assertRaises((ssl.SSLError, OSError, http.client.HTTPException)):
                    Http(server.http_port, tls_ca=pki + "/ca.pem", token=admin).request(
                        "GET", "/v1/objects")
            finally:
                server.stop()


class RefusalTest(unittest.TestCase):
    def test_plaintext_http_beyond_loopback_needs_tls_or_insecure(self):
        with tempfile.TemporaryDirectory() as d:
            r = subprocess.run([SERVER, "--db", d + "/lib.db", "--listen", "127.0.0.1:0",
                                "--http-listen", "0.0.0.0:0"], capture_output=True, text=True,
                               timeout=60)
            self.assertEqual(r.returncode, 2, r.stderr)
            self.assertIn("--http-listen 0.0.0.0:0", r.stderr)
            self.assertIn("--insecure", r.stderr)
            r = subprocess.run([SERVER, "--db", d + "/lib.db", "--listen", "127.0.0.1:0",
                                "--http-listen", "127.0.0.1:http"], capture_output=True,
                               text=True, timeout=60)
            self.assertEqual(r.returncode, 2, r.stderr)
            self.assertIn("127.0.0.1:http", r.stderr)


if __name__ == "__main__":
    unittest.main()
