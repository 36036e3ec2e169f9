"""A real HTTP server on 127.0.0.1 speaking the OpenAI chat-completions protocol, replaying scripted
behaviours, for testing the VLM annotator end to end."""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


def request_facts(body: dict) -> dict:
    """Episode length, sampled frame numbers and the K asked for, read back from the prompt."""
    texts = []
    for m in body["messages"]:
        content = m["content"]
        if isinstance(content, str):
            texts.append(content)
        else:
            texts += [p["text"] for p in content if p["type"] == "text"]
    text = "\n".join(texts)
    n = int(re.search(r"The video has (\d+) frames", text).group(1))
    sampled = [int(x) for x in re.findall(r"Frame (\d+):", text)]
    k = re.search(r"Use exactly (\d+) stages", text)
    return {"num_frames": n, "sampled": sampled, "k": int(k.group(1)) if k else None, "text": text,
            "turns": len(body["messages"])}


def segments_json(num_frames: int, sampled: list[int], k: int) -> str:
    """A valid answer: K stages with boundaries at evenly spread sampled frames."""
    cut = [sampled[round(i * (len(sampled) - 1) / k)] for i in range(1, k)]
    starts = [0, *cut]
    ends = [s - 1 for s in cut] + [num_frames - 1]
    return json.dumps([{"stage_number": i + 1, "start_frame": s, "end_frame": e}
                       for i, (s, e) in enumerate(zip(starts, ends, strict=True))])


def completion(text: str) -> tuple[int, str]:
    return 200, json.dumps({"id": "x", "object": "chat.completion",
                            "choices": [{"index": 0, "message": {"role": "assistant", "content": text}}]})


Behaviour = Callable[[dict, dict], tuple[int, str] | None]  # (body, facts) -> (status, body); None: hang


class ScriptedVLM:
    """Each request is answered by the next scripted behaviour; once they run out, by `default`."""

    def __init__(self, script: list[Behaviour] | None = None, default: Behaviour | None = None,
                 hang_seconds: float = 2.0, port: int = 0) -> None:
        """`port`: 0 for any free one; a previous server's port to stand in for it at the same URL."""
        self.script = list(script or [])
        self.default = default or valid(2)
        self.hang_seconds = hang_seconds
        self.requests: list[dict] = []
        self.headers: list[dict] = []
        self._lock = threading.Lock()
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # keep test output clean
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with owner._lock:
                    owner.requests.append(body)
                    owner.headers.append(dict(self.headers))
                    behaviour = owner.script.pop(0) if owner.script else owner.default
                result = behaviour(body, request_facts(body))
                if result is None:
                    time.sleep(owner.hang_seconds)
                    result = owner.default(body, request_facts(body))
                status, payload = result
                data = payload.encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (timeout)

        class Server(ThreadingHTTPServer):
            daemon_threads = True

            def handle_error(self, request, client_address):  # a client that gave up (timeout tests)
                pass

        self.server = Server(("127.0.0.1", port), Handler)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    @property
    def port(self) -> int:
        return self.server.server_address[1]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def __enter__(self) -> ScriptedVLM:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()


# -- behaviours ------------------------------------------------------------------------------
def valid(k_default: int) -> Behaviour:
    return lambda body, f: completion(segments_json(f["num_frames"], f["sampled"], f["k"] or k_default))


def text(answer: str | Callable[[dict], str]) -> Behaviour:
    return lambda body, f: completion(answer(f) if callable(answer) else answer)


def status(code: int) -> Behaviour:
    return lambda body, f: (code, json.dumps({"error": f"HTTP {code}"}))


def garbage() -> Behaviour:
    return lambda body, f: (200, "<html>this is not json</html>")


def hang() -> Behaviour:
    return lambda body, f: None
