"""``ricol-trl view``: the page of a real (tiny-model) RICOL run opened in headless Chromium --
the episode list, the pi / pi' bars, the coloured tokens, filters set from the URL and from the
form, no console error, a screenshot; markup in recorded text shown as text, never run; bad input
refused in one line naming the fix; 100k rows opening in seconds; the pictures of every family.

Chromium is required, not optional: without it these tests fail and say that ``.ci/run``
installs it.
"""

from __future__ import annotations

import json
import math
import re
import threading
import urllib.error
import urllib.request
from pathlib import Path

import datasets
import pytest

from benchmark_loader import load_benchmark
from ricol_trl.cli import main
from ricol_trl.envs import make_env
from ricol_trl.viewer import ViewerInputError, build_viewer, serve
from ricol_trl.viewer.pictures import PictureTable, draw_state, family_of, state_key
from test_trainer import trainer_for

viewer_load = load_benchmark("reliability/viewer_load")
PAYLOAD = "<script>window.__pwned=1</script><img src=x onerror=alert(1)>"


# ---------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """One RICOL iteration of a tiny model on babyai/goto (per-token advantages, so the tokens are
    coloured), with the tokenizer saved in output_dir as ``save_model`` does."""
    root = tmp_path_factory.mktemp("viewer_run")
    trainer = trainer_for(root, loss_type="token_awr", eval_episodes=0)
    trainer.train()
    trainer.save_model()
    return root / "out"


@pytest.fixture(scope="module")
def chromium(tmp_path_factory):
    try:
        viewer_load.find_chromium()
    except RuntimeError as error:
        pytest.fail(str(error))   # never a skip: .ci/run installs it
    with viewer_load.Chromium(tmp_path_factory.mktemp("chromium-profile")) as browser:
        yield browser


@pytest.fixture()
def browser(chromium):
    """The module's Chromium with its error and dialog records cleared for this test."""
    chromium.errors.clear()
    chromium.dialogs.clear()
    return chromium


def rows_of(run_dir: Path) -> datasets.Dataset:
    return datasets.load_from_disk(str(run_dir / "trajectories/iteration-0000/rows"))


def page_url(page: Path, fragment: str = "") -> str:
    return page.resolve().as_uri() + (f"#{fragment}" if fragment else "")


def listed(browser) -> list[str]:
    return browser.evaluate("[...document.querySelectorAll('#episodes tbody tr')].map(r => r.dataset.episode)")


# ---------------------------------------------------------------------------------- the page
def test_page_of_a_real_run_shows_episodes_bars_and_coloured_tokens(run_dir, browser, tmp_path, capsys):
    page = tmp_path / "run.html"
    assert main(["view", str(run_dir), "-o", str(page)]) == 0
    printed = capsys.readouterr().out
    assert re.search(rf"wrote {re.escape(str(page))} \(\d+\.\d\d MB", printed)   # the size is printed
    rows = rows_of(run_dir)
    first = rows[0]["episode_id"]
    steps = sum(1 for e in rows["episode_id"] if e == first)

    browser.open(page_url(page, f"ep={first}"))
    assert sorted(listed(browser)) == sorted(set(rows["episode_id"]))
    assert browser.evaluate("document.querySelectorAll('article.step').length") == steps
    # pi and pi' bars: one row per action, both bars, widths from the probabilities
    actions = rows[0]["actions"]
    assert browser.evaluate("document.querySelectorAll('article.step')[0].querySelectorAll('.bars tr').length") == len(actions)
    widths = browser.evaluate("[...document.querySelectorAll('article.step')[0].querySelectorAll('.bar.pi')].map(b => parseFloat(b.style.width))")
    expected = [100 * math.exp(v) for v in rows[0]["logprobs_base"]]
    assert widths == pytest.approx(expected, abs=0.11)
    assert browser.evaluate("document.querySelectorAll('article.step')[0].querySelectorAll('.bar.icl').length") == len(actions)
    assert browser.evaluate("document.querySelector('article.step .bars tr.taken').dataset.action") == rows[0]["action"]
    # the taken action's tokens, decoded with the run's tokenizer, coloured by their advantage
    tokens = browser.evaluate("[...document.querySelectorAll('article.step')[0].querySelectorAll('.tok')]"
                              ".map(t => [t.querySelector('.t').textContent, getComputedStyle(t).backgroundColor])")
    assert len(tokens) == len(rows[0]["completion_ids"]) == len(rows[0]["token_advantages"])
    assert "".join(text for text, _ in tokens).startswith(rows[0]["action"])
    for (_, colour), value in zip(tokens, rows[0]["token_advantages"]):
        if value != 0:
            assert colour.startswith("rgba(22, 163, 74" if value > 0 else "rgba(220, 38, 38")
    # the state picture is minigrid's rendering, embedded
    assert browser.evaluate("document.querySelector('article.step .picture img').src.startsWith('data:image/png;base64,')")
    assert browser.evaluate("document.querySelector('article.step .feedback li').textContent") == rows[0]["feedback"][0]
    assert browser.evaluate("document.querySelectorAll('#curves figure.curve').length") >= 2   # success rate, KL, ...
    assert browser.errors == [] and browser.dialogs == []
    shot = browser.screenshot(tmp_path / "viewer.png")
    print(f"screenshot of the viewer: {shot}")
    assert shot.stat().st_size > 10_000


def test_filters_work_from_the_url_and_from_the_form(run_dir, browser, tmp_path):
    # The run's rows, with its first episode marked successful and given a positive advantage and
    # every other episode a negative one: the tiny model's run has no success and advantages of
    # ~1e-4 (their signs hang on the precision), so every filter below selects a non-empty part
    # of the episodes, never all of them, whatever the machine.
    run_rows = rows_of(run_dir)
    first = run_rows[0]["episode_id"]
    advantage = [0.25 if e == first else -0.25 for e in run_rows["episode_id"]]
    success = [e == first for e in run_rows["episode_id"]]
    rows = (run_rows.remove_columns(["advantage", "episode_success"]).add_column("advantage", advantage)
            .add_column("episode_success", success))
    rows.save_to_disk(str(tmp_path / "rows"))
    page = tmp_path / "run.html"
    build_viewer(str(tmp_path / "rows"), page)
    by_episode: dict[str, list[float]] = {}
    for episode, value in zip(rows["episode_id"], rows["advantage"], strict=True):
        by_episode.setdefault(episode, []).append(value)
    positive = sorted(e for e, values in by_episode.items() if sum(values) / len(values) > 0)
    negative = sorted(e for e, values in by_episode.items() if sum(values) / len(values) < 0)
    successful = sorted({e for e, ok in zip(rows["episode_id"], rows["episode_success"], strict=True) if ok})
    assert positive == successful == [first] and negative and first not in negative

    browser.open(page_url(page))
    assert sorted(listed(browser)) == sorted(by_episode)   # unfiltered: every episode
    browser.open(page_url(page, "adv=pos&env=babyai/goto&it=0"))
    assert sorted(listed(browser)) == positive
    browser.open(page_url(page, "adv=neg"))
    assert sorted(listed(browser)) == negative
    browser.open(page_url(page, "success=1"))
    assert sorted(listed(browser)) == successful
    # the form, driven by a script: a search that matches nothing empties the list and goes in the URL
    browser.open(page_url(page))
    browser.evaluate("(() => { const s = document.querySelector('#filters [name=q]'); s.value = 'no such mission';"
                     " s.dispatchEvent(new Event('input', {bubbles: true})); })()")
    browser.wait_for("document.querySelectorAll('#episodes tbody tr').length === 0")
    assert "q=no+such+mission" in browser.evaluate("location.hash")
    assert browser.errors == []


def test_markup_in_recorded_text_is_shown_as_text_and_never_run(run_dir, browser, tmp_path):
    rows = rows_of(run_dir)
    feedback = [[PAYLOAD] if i == 0 else f for i, f in enumerate(rows["feedback"])]
    observation = [("<b>bold?</b> " + PAYLOAD + " </script><!--") if i == 0 else o for i, o in enumerate(rows["observation"])]
    hostile = rows.remove_columns(["feedback", "observation"]).add_column("feedback", feedback).add_column("observation", observation)
    hostile.save_to_disk(str(tmp_path / "hostile"))
    page = tmp_path / "hostile.html"
    build_viewer(str(tmp_path / "hostile"), page)
    text = page.read_text()
    assert PAYLOAD not in text and "<b>bold?" not in text          # escaped in the embedded JSON
    assert text.count("<script") == 5                               # the page's own blocks only

    browser.open(page_url(page, f"ep={rows[0]['episode_id']}"))
    assert browser.evaluate("document.querySelector('article.step .feedback li').textContent") == PAYLOAD
    assert browser.evaluate("document.querySelector('article.step pre.obs').textContent") == observation[0]
    assert browser.evaluate("typeof window.__pwned") == "undefined"
    assert browser.evaluate("document.querySelectorAll('img[src=x], #episode b, #episode script').length") == 0
    assert browser.dialogs == [] and browser.errors == []


def test_the_picture_budget_is_said_on_the_page(run_dir, browser, tmp_path):
    page = tmp_path / "budget.html"
    report = build_viewer(str(run_dir), page, picture_budget_mb=0.0001)   # room for one picture
    assert report.pictures == 1 and report.pictures_left_out > 0
    browser.open(page_url(page))
    note = browser.evaluate("(n => n.hidden ? '' : n.textContent)(document.getElementById('picture-note'))")
    assert "budget" in note and str(report.pictures_left_out) in note
    assert browser.errors == []


# ---------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("damage,expected", [
    (lambda d: d.remove_columns(["action_index", "reward"]), r"missing column\(s\) \['action_index', 'reward'\]"),
    (lambda d: d.remove_columns("schema_version").add_column("schema_version", [7] * len(d)), r"upgrade ricol-trl"),
    (lambda d: d.remove_columns("schema_version").add_column("schema_version", [0] * len(d)), r"collect the trajectories again"),
])
def test_a_dataset_of_another_schema_is_refused_in_one_line_naming_the_fix(run_dir, tmp_path, capsys, damage, expected):
    damage(rows_of(run_dir)).save_to_disk(str(tmp_path / "bad"))
    capsys.readouterr()   # the save's progress bar
    assert main(["view", str(tmp_path / "bad"), "-o", str(tmp_path / "bad.html")]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("ricol-trl view: ") and "\n" not in error
    assert re.search(expected, error), error
    assert not (tmp_path / "bad.html").exists()


def test_one_iterations_rows_folder_finds_the_runs_tokenizer_and_metrics(run_dir, tmp_path):
    page = tmp_path / "rows.html"
    report = build_viewer(str(run_dir / "trajectories/iteration-0000/rows"), page)
    assert report.tokenizer and report.rows == len(rows_of(run_dir))
    assert 'class="curve"' in page.read_text()


def test_unreadable_paths_are_refused_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)   # "nobody/no-such-dataset" is then no folder, only a Hub id (offline)
    (tmp_path / "empty").mkdir()
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "torn").mkdir()
    (tmp_path / "torn" / "dataset_info.json").write_text("{")
    for path, expected in [(tmp_path / "missing", "no such file or folder"), (tmp_path / "empty", "holds no trajectories"),
                           (tmp_path / "notes.txt", "not a trajectory file"), (tmp_path / "torn", "not a readable datasets folder"),
                           ("nobody/no-such-dataset", "not loadable from the Hub")]:
        assert main(["view", str(path), "-o", str(tmp_path / "x.html")]) == 2
        error = capsys.readouterr().err.strip()
        assert "\n" not in error and expected in error and str(path) in error, error



def test_a_negative_picture_budget_is_refused(run_dir, tmp_path):
    with pytest.raises(ViewerInputError, match="picture-budget"):
        build_viewer(str(run_dir), tmp_path / "x.html", picture_budget_mb=-1)


# ---------------------------------------------------------------------------------- scale, serve
@pytest.mark.slow
def test_100k_rows_open_in_seconds(run_dir, browser, tmp_path):
    big = viewer_load.repeat_rows(rows_of(run_dir), 100_000)
    big.save_to_disk(str(tmp_path / "big"))
    page = tmp_path / "big.html"
    report = build_viewer(str(tmp_path / "big"), page)
    assert report.rows >= 100_000
    figures = viewer_load.measure(page, browser, runs=1)
    print(f"100k rows: {figures['mb']} MB, first list after {figures['ready_ms']} ms ({figures['wall_s']} s wall)")
    assert figures["errors"] == []
    assert figures["ready_ms"] < 10_000 and report.bytes < 80e6
    # opening one episode parses only that episode's line
    last = big[len(big) - 1]["episode_id"]
    seconds = browser.open(page_url(page, f"ep={last}"), ready="window.__viewer && window.__viewer.steps > 0")
    assert seconds < 10 and browser.errors == []


def test_serve_answers_with_the_page_on_localhost(tmp_path):
    page = tmp_path / "p.html"
    page.write_text("<!doctype html><title>x</title>")
    address = []
    ready = threading.Event()
    thread = threading.Thread(target=serve, args=(page,), kwargs={"port": 0, "ready": lambda url: (address.append(url), ready.set())},
                              daemon=True)
    thread.start()
    assert ready.wait(10)
    assert address[0].startswith("http://127.0.0.1:")
    with urllib.request.urlopen(address[0], timeout=10) as reply:
        assert reply.read() == page.read_bytes()
    with pytest.raises(urllib.error.HTTPError, match="HTTP Error 404"):
        urllib.request.urlopen(address[0] + "etc/passwd", timeout=10)


# ---------------------------------------------------------------------------------- pictures
@pytest.mark.parametrize("env_id,prefix", [("babyai/goto", "data:image/png"), ("keydoor", "data:image/svg+xml"),
                                           ("babaisai/goto_win", "data:image/png")])
def test_every_family_gets_a_picture_of_its_state(env_id, prefix):
    env = make_env(env_id)
    observation, info = env.reset(seed=0)
    family = family_of(env_id)
    key = state_key(family, json.loads(json.dumps(info["state"], default=lambda v: v.tolist())), observation)
    assert key is not None
    uri = draw_state(family, key)
    assert uri.startswith(prefix) and len(uri) < 20_000
    table = PictureTable(budget=10 ** 6)
    state = json.dumps(info["state"], default=lambda v: v.tolist())
    assert table.fill([(family, state, observation)] * 3) == [0, 0, 0]   # one picture per distinct state
