"""An OpenAI-compatible chat-completions server on 127.0.0.1 with switchable failure modes.

Used by the reflector tests and the fault-injection suite: every fault is real HTTP (a refused
port, status codes, a connection closed mid-body, an answer that never comes in time).

Modes (``server.mode``): ``"ok"`` answers ``Feedback: at step <t>, go left.``; ``"slow"`` the
same after 1 s; ``"hang"`` after ``hang_seconds``; ``"429"`` answers 429 (``Retry-After`` set to
``server.retry_after``, ``"0"`` by default) to the first attempt of every prompt, then ok; ``"500"`` always 500; ``"malformed"`` a cut JSON
body; ``"close"`` promises a longer body than it sends, then closes the connection; ``"empty"`` an
empty message; ``"garbage"`` symbols and control characters; ``"huge"`` ~100 000 characters;
``"answer"`` the text in ``server.answer``; ``"model"`` what ``server.respond(messages)`` returns
(a stand-in model reading the prompt it was sent). With ``server.fail_first = n`` the first ``n``
attempts of every prompt get HTTP 500 before the mode answers. With ``server.gather = n`` every
request waits (up to ``gather_timeout`` s) until ``n`` requests have been in flight at once, so a
client's concurrency shows whatever the machine's load; ``server.gathered`` is set once it happened.
"""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

HUGE_ANSWER = "Feedback: " + "Go left, then keep going towards the goal without stopping. " * 1700
GARBAGE_ANSWER = "\x00\x07 #### ;;;; 0x7f3a || \x1b[31m ~~ 12345 %%%% \ufffd\ufffd"


class FakeOpenAI:
    """The server (a context manager): ``url`` is the API root, ``requests`` what it received."""

    def __init__(self):
        self.mode = "ok"
        self.delay = 0.0
        self.hang_seconds = 3.0
        self.retry_after = "0"
        self.answer = ""
        self.respond = None
        self.fail_first = 0
        self.gather = 0
        self.gather_timeout = 30.0
        self.gathered = threading.Event()
        self.requests = []
        self.attempts: dict[str, int] = {}
        self.in_flight = 0
        self.max_in_flight = 0
        self.lock = threading.Lock()
        fake = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def _chat(self, content: str) -> bytes:
                return json.dumps({"id": "x", "object": "chat.completion",
                                   "choices": [{"index": 0, "message": {"role": "assistant", "content": content}}]}).encode()

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                prompt = body["messages"][-1]["content"]
                with fake.lock:
                    fake.requests.append({"path": self.path, "auth": self.headers.get("Authorization"), "body": body})
                    fake.attempts[prompt] = fake.attempts.get(prompt, 0) + 1
                    attempt = fake.attempts[prompt]
                    fake.in_flight += 1
                    fake.max_in_flight = max(fake.max_in_flight, fake.in_flight)
                    if fake.gather and fake.in_flight >= fake.gather:
                        fake.gathered.set()
                done = False
                try:
                    if fake.gather:
                        fake.gathered.wait(fake.gather_timeout)
                    time.sleep(fake.delay)
                    mode = fake.mode
                    if mode == "slow":
                        time.sleep(1.0)
                    if mode == "hang":
                        time.sleep(fake.hang_seconds)
                    length = None
                    if mode == "500" or (mode == "429" and attempt == 1) or attempt <= fake.fail_first:
                        code = 429 if mode == "429" and attempt == 1 else 500
                        payload = json.dumps({"error": {"message": f"echo {self.headers.get('Authorization')}"}}).encode()
                        self.send_response(code)
                        if code == 429:
                            self.send_header("Retry-After", fake.retry_after)
                    elif mode == "malformed":
                        payload = b'{"choices": [ {"message": '
                        self.send_response(200)
                    elif mode == "close":
                        payload = self._chat("Feedback: this answer is cut")[:20]
                        length = 400   # more than is sent: the client sees the connection close mid-body
                        self.send_response(200)
                    else:
                        if mode == "empty":
                            content = ""
                        elif mode == "garbage":
                            content = GARBAGE_ANSWER
                        elif mode == "huge":
                            content = HUGE_ANSWER
                        elif mode == "answer":
                            content = fake.answer
                        elif mode == "model":
                            content = fake.respond(body["messages"])
                        else:
                            step = prompt.split("At step ")[1].split(" ")[0]
                            content = f"Feedback: at step {step}, go left."
                        payload = self._chat(content)
                        self.send_response(200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(length if length is not None else len(payload)))
                    if length is not None:
                        self.send_header("Connection", "close")
                    # Leave the in-flight count before answering: once the client has the answer
                    # it may send its next request before this thread gets the lock back.
                    with fake.lock:
                        fake.in_flight -= 1
                    done = True
                    self.end_headers()
                    self.wfile.write(payload)
                    if length is not None:
                        self.wfile.flush()
                        self.close_connection = True
                except (BrokenPipeError, ConnectionResetError):
                    pass
                finally:
                    if not done:
                        with fake.lock:
                            fake.in_flight -= 1

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()


def refused_url() -> str:
    """An API root on 127.0.0.1 where nothing listens (connections are refused)."""
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    return f"http://127.0.0.1:{port}/v1"
