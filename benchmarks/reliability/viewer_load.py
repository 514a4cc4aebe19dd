"""Size and load time of the trajectory viewer's page in headless Chromium.

Builds the page of a real run, then of a synthetic run of ``--rows`` rows made of that run's rows
repeated (each copy a new episode id, its iteration kept), opens each in headless Chromium through
the DevTools protocol and reports the file size and the time from navigation to the first
rendered list (``window.__viewer.readyMs``), plus any console error. ``--distinct-pictures`` moves
the BabyAI agent in every copy, so that copies need pictures of their own. ``--random-rollouts``
replaces the synthetic run by ``--rows`` rows of babyai/goto played by a uniform random policy on
fresh seeds: every state distinct, the worst case for the picture budget.

    python benchmarks/reliability/viewer_load.py outputs/goto_learning_search/ricol_reference-seed0 --rows 100000

The :class:`Chromium` driver here (a small DevTools-protocol client on ``websockets``) is also
what tests/test_viewer.py opens pages with.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

__all__ = ["Chromium", "find_chromium", "repeat_rows", "measure", "main"]

_INSTALL_HINT = ("headless Chromium is needed: .ci/run installs it (apt-get install -y chromium); "
                 "or put a chromium / chromium-browser / google-chrome on PATH")


def find_chromium() -> str:
    """The path of a Chromium executable; ``RuntimeError`` naming ``.ci/run`` when there is none."""
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        found = shutil.which(name)
        if found:
            return found
    raise RuntimeError(_INSTALL_HINT)


class Chromium:
    """Headless Chromium driven over the DevTools protocol: open a page, evaluate JavaScript,
    collect console errors, exceptions and dialogs (an ``alert`` is recorded and dismissed), take
    screenshots. Use as a context manager."""

    def __init__(self, profile: str | os.PathLike | None = None, width: int = 1400, height: int = 1000):
        self._own_profile = profile is None
        self.profile = Path(profile or tempfile.mkdtemp(prefix="ricol-chromium-"))
        self.width, self.height = width, height
        self.errors: list[str] = []
        self.dialogs: list[str] = []
        self._next = 0
        self._process = None
        self._socket = None

    # -- lifetime ---------------------------------------------------------------------------
    def __enter__(self) -> "Chromium":
        from websockets.sync.client import connect

        (self.profile / "DevToolsActivePort").unlink(missing_ok=True)
        self._log = open(self.profile / "chromium.log", "wb")
        self._process = subprocess.Popen(
            [find_chromium(), "--headless", "--disable-gpu", "--no-sandbox", "--no-first-run",
             "--no-default-browser-check", "--disable-extensions", "--remote-debugging-port=0",
             f"--user-data-dir={self.profile}", f"--window-size={self.width},{self.height}", "about:blank"],
            stdout=self._log, stderr=subprocess.STDOUT)
        port = self._port()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as reply:
            pages = [t for t in json.loads(reply.read()) if t.get("type") == "page"]
        self._socket = connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=20).__enter__()
        for domain in ("Page", "Runtime", "Log"):
            self.call(f"{domain}.enable")
        return self

    def __exit__(self, *exc) -> None:
        if self._socket is not None:
            self._socket.__exit__(None, None, None)
        if self._process is not None:
            self._process.terminate()
            try:
                self._process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._process.kill()
        self._log.close()
        if self._own_profile:
            shutil.rmtree(self.profile, ignore_errors=True)

    def _port(self, timeout: float = 30.0) -> int:
        """The DevTools port Chromium chose (it writes it to ``DevToolsActivePort``)."""
        path, deadline = self.profile / "DevToolsActivePort", time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._process.poll() is not None:
                raise RuntimeError(f"chromium exited with {self._process.returncode}; see {self.profile / 'chromium.log'}")
            if path.exists() and path.read_text().strip():
                return int(path.read_text().split()[0])
            time.sleep(0.05)
        raise RuntimeError(f"chromium did not open its DevTools port in {timeout:.0f} s")

    # -- protocol ---------------------------------------------------------------------------
    def call(self, method: str, timeout: float = 60.0, **params) -> dict:
        """Send one DevTools command and return its result (events met meanwhile are recorded)."""
        self._next += 1
        ident = self._next
        self._socket.send(json.dumps({"id": ident, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            message = json.loads(self._socket.recv(timeout=max(0.01, deadline - time.monotonic())))
            if message.get("id") == ident:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            self._event(message)

    def _event(self, message: dict) -> None:
        method, params = message.get("method"), message.get("params", {})
        if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            self.errors.append("console: " + " ".join(str(a.get("value", a.get("description", ""))) for a in params.get("args", [])))
        elif method == "Runtime.exceptionThrown":
            details = params.get("exceptionDetails", {})
            self.errors.append("exception: " + str(details.get("exception", {}).get("description", details.get("text"))))
        elif method == "Log.entryAdded" and params.get("entry", {}).get("level") == "error":
            self.errors.append("log: " + params["entry"].get("text", ""))
        elif method == "Page.javascriptDialogOpening":
            self.dialogs.append(params.get("message", ""))
            self._socket.send(json.dumps({"id": 0, "method": "Page.handleJavaScriptDialog", "params": {"accept": False}}))

    def evaluate(self, expression: str, timeout: float = 60.0):
        """The value of a JavaScript expression in the page (JSON-serialisable values)."""
        result = self.call("Runtime.evaluate", timeout=timeout, expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression!r} threw: {result['exceptionDetails'].get('exception', {}).get('description')}")
        return result.get("result", {}).get("value")

    def open(self, url: str, ready: str = "window.__viewer && window.__viewer.ready", timeout: float = 60.0) -> float:
        """Navigate to ``url`` and wait until ``ready`` is true; return the wall seconds it took."""
        self.call("Page.navigate", url="about:blank")
        started = time.perf_counter()
        self.call("Page.navigate", url=url, timeout=timeout)
        self.wait_for(ready, timeout)
        return time.perf_counter() - started

    def wait_for(self, condition: str, timeout: float = 60.0) -> None:
        """Poll until the JavaScript ``condition`` is truthy."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if self.evaluate(f"Boolean({condition})", timeout=timeout):
                    return
            except RuntimeError:
                pass   # the page is still loading: its context changes under the call
            time.sleep(0.05)
        raise TimeoutError(f"{condition!r} not true after {timeout:.0f} s")

    def screenshot(self, path: str | os.PathLike, full_page: bool = True) -> Path:
        """Save a PNG screenshot of the page (the whole page by default)."""
        params = {"format": "png"}
        if full_page:
            size = self.evaluate("[document.documentElement.scrollWidth, document.documentElement.scrollHeight]")
            params.update(captureBeyondViewport=True,
                          clip={"x": 0, "y": 0, "width": max(size[0], 1), "height": min(max(size[1], 1), 12000), "scale": 1})
        data = self.call("Page.captureScreenshot", **params)["data"]
        Path(path).write_bytes(base64.b64decode(data))
        return Path(path)


# --------------------------------------------------------------------------------- measuring
def repeat_rows(dataset, rows: int, distinct_pictures: bool = False, tag: str = "x"):
    """About ``rows`` rows made of ``dataset``'s rows repeated, each copy's episodes under new ids
    (``<id>-<tag><copy>``); the heavy columns the viewer does not read (the prompt, ...) are dropped.
    ``distinct_pictures`` moves the BabyAI agent to another free cell and heading in every copy."""
    import datasets
    import pyarrow as pa

    keep = [c for c in dataset.column_names if c not in ("prompt", "feedback_raw", "token_delta", "token_log_z",
                                                          "token_logprobs_base", "token_logprobs_icl", "train_weights")]
    base = dataset.select_columns(keep).with_format("arrow")[:]
    copies = max(1, -(-rows // max(len(base), 1)))
    table = pa.concat_tables([base] * copies)   # views of the same Arrow buffers: no copy
    episodes = base.column("episode_id").to_pylist()
    ids = [f"{e}-{tag}{copy:05d}" for copy in range(copies) for e in episodes]
    table = table.set_column(table.schema.get_field_index("episode_id"), "episode_id", pa.array(ids, pa.string()))
    if distinct_pictures and "env_state" in keep:
        states = base.column("env_state").to_pylist()
        moved = [_moved(s, copy) if copy else s for copy in range(copies) for s in states]
        table = table.set_column(table.schema.get_field_index("env_state"), "env_state", pa.array(moved, pa.string()))
    return datasets.Dataset(table)


def _moved(env_state: str, copy: int) -> str:
    """A BabyAI state with the agent on the ``copy``-th free cell (and heading), so its picture
    differs from the original's."""
    if not env_state or '"agent_pos"' not in env_state:
        return env_state
    state = json.loads(env_state)
    free = [(x, y) for x, column in enumerate(state["grid"]) for y, cell in enumerate(column) if cell[0] == 1]
    if free:
        state["agent_pos"] = list(free[copy % len(free)])
        state["agent_dir"] = (state["agent_dir"] + copy // len(free)) % 4
    return json.dumps(state, separators=(",", ":"))


def measure(page: str | os.PathLike, chromium: Chromium, runs: int = 3) -> dict:
    """File size and load time of ``page``: the median of ``runs`` fresh navigations."""
    page = Path(page).resolve()
    walls, readies = [], []
    for _ in range(runs):
        walls.append(chromium.open(page.as_uri()))
        readies.append(chromium.evaluate("window.__viewer.readyMs"))
    return {"bytes": page.stat().st_size, "mb": round(page.stat().st_size / 1e6, 2),
            "ready_ms": round(sorted(readies)[len(readies) // 2]), "wall_s": round(sorted(walls)[len(walls) // 2], 2),
            "errors": list(chromium.errors)}


def _synthetic_source(run: str, rows: int, distinct: bool):
    """The run's parts, each repeated so that all of them hold about ``rows`` rows."""
    from ricol_trl.viewer import Part, Source
    from ricol_trl.viewer.sources import open_source

    source = open_source(run)
    total = sum(len(p.dataset) for p in source.parts)
    parts = [Part(repeat_rows(p.dataset, rows * len(p.dataset) // total, distinct, tag=f"i{n}-"), p.iteration, p.metrics,
                  where=p.where) for n, p in enumerate(source.parts)]
    return Source(parts, label=f"{source.label} x{rows // max(total, 1)} (synthetic)", run_dir=source.run_dir)


def random_rollouts(rows: int, env: str = "babyai/goto", chunk: int = 200):
    """At least ``rows`` rows of ``env`` played by a uniform random policy, each episode on its own
    seed (so every state, and its picture, is new)."""
    import datasets

    from ricol_trl.prompts import WindowedPrompter

    from ricol_trl.rollout import RandomPolicy, RolloutSettings, collect_rollouts

    parts, total, seed = [], 0, 100_000
    while total < rows:
        part = collect_rollouts(RandomPolicy(seed=seed), env, num_episodes=chunk, num_envs=10, seed=seed, prompter=WindowedPrompter(history_window=2),
                                settings=RolloutSettings(episode_id_prefix=f"s{seed}-", progress=False))
        parts.append(part.remove_columns("prompt"))
        total, seed = total + len(part), seed + chunk
    return datasets.concatenate_datasets(parts)


def main(argv: list[str] | None = None) -> dict:
    """Measure the page of ``run`` and of its ``--rows``-row synthetic copy; print the figures as JSON."""
    from ricol_trl.viewer import build_viewer, write_viewer

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", help="a run's output_dir (or any path ricol-trl view takes)")
    parser.add_argument("--rows", type=int, default=100_000, help="rows of the synthetic run (default 100000)")
    parser.add_argument("--distinct-pictures", action="store_true", help="every copy's BabyAI states look different")
    parser.add_argument("--random-rollouts", action="store_true",
                        help="the synthetic run: random-policy babyai/goto episodes on fresh seeds (every state new)")
    parser.add_argument("--picture-budget", type=float, default=16.0, help="MB of pictures (default 16)")
    parser.add_argument("--out", default=None, help="folder for the pages (default: a temporary one)")
    args = parser.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="ricol-viewer-"))
    out.mkdir(parents=True, exist_ok=True)
    figures = {}
    started = time.perf_counter()
    real = build_viewer(args.run, out / "real.html", picture_budget_mb=args.picture_budget)
    figures["real"] = {"rows": real.rows, "episodes": real.episodes, "pictures": real.pictures,
                       "build_s": round(time.perf_counter() - started, 1)}
    if args.random_rollouts:
        from ricol_trl.viewer import Part, Source

        source = Source([Part(random_rollouts(args.rows), None, where="random rollouts")], label="random babyai/goto")
    else:
        source = _synthetic_source(args.run, args.rows, args.distinct_pictures)
    started = time.perf_counter()   # the page only, not the making of its rows
    synthetic = write_viewer(source, out / "synthetic.html", picture_budget_mb=args.picture_budget)
    figures["synthetic"] = {"rows": synthetic.rows, "episodes": synthetic.episodes, "pictures": synthetic.pictures,
                            "picture_mb": round(synthetic.picture_bytes / 1e6, 2), "steps_mb": round(synthetic.data_bytes / 1e6, 2),
                            "pictures_left_out": synthetic.pictures_left_out, "build_s": round(time.perf_counter() - started, 1)}
    with Chromium() as chromium:
        figures["real"].update(measure(out / "real.html", chromium))
        figures["synthetic"].update(measure(out / "synthetic.html", chromium))
        first = source.parts[0].dataset[0]["episode_id"]
        opened = chromium.open((out / "synthetic.html").resolve().as_uri() + f"#ep={first}",
                               ready="window.__viewer && window.__viewer.steps > 0")
        figures["synthetic"]["open_episode_s"] = round(opened, 2)
        figures["synthetic"]["errors"] = list(chromium.errors)
    figures["chromium"] = subprocess.run([find_chromium(), "--version"], capture_output=True, text=True).stdout.strip()
    print(json.dumps(figures, indent=2))
    return figures


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    main()
