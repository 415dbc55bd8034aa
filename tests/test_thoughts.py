"""Tests of reasoning-thought generation (navimaster_jax/data/thoughts.py, data/thought_client.py,
data/annotate.py).

The OpenAI-compatible client (the `openai` SDK underneath) is exercised against a real HTTP server on
127.0.0.1 (port 0) that the test starts; it serves the chat-completions contract and scripted failures.
"""

from __future__ import annotations

import base64
import dataclasses
import email.utils
import http.server
import io
import json
import logging
import os
import threading
import time

import numpy as np
import pytest
from PIL import Image

from navimaster_jax.actions import Action, ActionType, Domain
from navimaster_jax.data import thought_client as tc
from navimaster_jax.data import thoughts as th
from navimaster_jax.data.annotate import draw_corner_label, draw_point_marker
from navimaster_jax.data.dataset import DatasetWriter, read_dataset
from navimaster_jax.data.trajectory import Step, Trajectory
from navimaster_jax.envs.gui import generate_expert_trajectories, replay

KEY_ENV = "NAVIMASTER_TEST_CHAT_KEY"
SECRET = "sk-test-0123456789abcdef-SECRET"


@pytest.fixture(scope="module")
def gui_trajs():
    return list(generate_expert_trajectories(3, seed=5, resolutions=((1080, 2400),), scale=0.15))


def _embodied_traj() -> Trajectory:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    steps = [
        Step(
            image=img,
            action=Action(ActionType.MOVETO, point=(40.0, 100.0)),
            depth=np.ones((120, 160), np.float32),
        ),
        Step(image=img, action=Action(ActionType.TURN_LEFT)),
        Step(image=img, action=Action(ActionType.STOP)),
    ]
    return Trajectory(
        "Find the bed", Domain.EMBODIED, steps, "embodied_sim", "ep0", {"target_category": "bed"}
    )


# ---- prompts, labels and markers -----------------------------------------------------------------------


def test_prompts_carry_the_papers_wording():
    for phrase in (
        'text label "before" on the bottom right',
        "Next point",
        "around 60 words and in a single line",
        "first-person",
    ):
        assert phrase in th.EMBODIED_THOUGHT_PROMPT
    for phrase in (
        'text label "after" on the bottom right',
        "This is the related apps:",
        "avoid any description related to the after screenshot",
        "Use first-person perspective.",
    ):
        assert phrase in th.GUI_THOUGHT_PROMPT


def test_corner_label_touches_only_the_bottom_right_and_copies():
    img = np.full((200, 100, 3), 90, np.uint8)
    out = draw_corner_label(img, "before")
    assert (img == 90).all(), "input was modified"
    changed = np.argwhere((out != img).any(-1))
    assert changed.size and changed[:, 0].min() > 200 * 0.75 and changed[:, 1].min() > 100 * 0.4
    assert not np.array_equal(draw_corner_label(img, "after"), out)
    with pytest.raises(ValueError, match="image must be uint8"):
        draw_corner_label(img.astype(np.float32), "before")


def test_point_marker_is_red_at_the_point_and_clamped():
    img = np.zeros((120, 160, 3), np.uint8)
    out = draw_point_marker(img, (40, 100), "Next point")
    assert tuple(out[100, 40]) == (255, 0, 0)
    edge = draw_point_marker(img, (500, -20))  # off-frame targets are drawn on the border
    assert tuple(edge[0, 159]) == (255, 0, 0)
    with pytest.raises(ValueError, match="finite"):
        draw_point_marker(img, (float("nan"), 3))


def test_gui_request_has_before_after_and_step_fields(gui_trajs):
    traj = gui_trajs[0]
    req = th.build_request(traj, 0)
    assert len(req.images) == 2
    assert np.array_equal(req.images[0], draw_corner_label(traj.steps[0].image, "before"))
    assert np.array_equal(req.images[1], draw_corner_label(traj.steps[1].image, "after"))
    assert traj.instruction in req.text and traj.steps[0].meta["step_instruction"] in req.text
    assert json.dumps(traj.steps[0].action.to_dict(), ensure_ascii=False) in req.text
    assert traj.meta["apps"][0] in req.text
    last = th.build_request(traj, len(traj) - 1)
    assert len(last.images) == 1 and last.text.endswith(th.NO_AFTER_NOTE)
    _, frames = replay(traj)  # the simulator rebuilds the final step's after-screenshot
    final = th.build_request(traj, len(traj) - 1, after_image=frames[-1])
    assert len(final.images) == 2 and np.array_equal(final.images[1], draw_corner_label(frames[-1], "after"))
    with pytest.raises(IndexError, match="step_index"):
        th.build_request(traj, len(traj))


def test_embodied_request_marks_the_moveto_target():
    traj = _embodied_traj()
    req = th.build_request(traj, 0)
    assert len(req.images) == 1
    assert tuple(req.images[0][100, 40]) == (255, 0, 0)
    assert '{"action_type": "move", "x": 40, "y": 100}' in req.text and "Find the bed" in req.text
    turn = th.build_request(traj, 1)
    assert '{"action_type": "turn_left"}' in turn.text
    assert np.array_equal(turn.images[0], draw_corner_label(traj.steps[1].image, "before"))


# ---- template and policy generators ----------------------------------------------------------------------


def test_template_thoughts_are_deterministic_one_line_and_specific(gui_trajs):
    gen = th.TemplateThoughtGenerator()
    trajs = [*gui_trajs, _embodied_traj()]
    out = gen.annotate(trajs)
    again = th.TemplateThoughtGenerator().annotate(trajs)
    assert [s.thought for t in out for s in t.steps] == [s.thought for t in again for s in t.steps]
    assert all(s.thought == "" for t in trajs for s in t.steps), "inputs were modified"
    for t in out:
        for s in t.steps:
            assert s.thought and "\n" not in s.thought and "{" not in s.thought
            assert 4 <= len(s.thought.split()) <= 60
            if s.meta.get("element_label") and s.action.type in (ActionType.CLICK, ActionType.LONG_PRESS):
                assert s.meta["element_label"] in s.thought
    emb = out[-1]
    assert "bed" in emb.steps[0].thought and "(40, 100)" in emb.steps[0].thought
    assert emb.steps[0].image is trajs[-1].steps[0].image  # images are shared, not copied


def test_policy_generator_calls_generate_fn_with_messages_and_images(gui_trajs):
    calls = []

    def fake(messages, images):
        calls.append((messages, images))
        return '  "<think>Opening the app first\n is needed.</think>"  '

    gen = th.PolicyThoughtGenerator(fake)
    traj = gui_trajs[1]
    assert gen.generate(traj, 0) == "Opening the app first is needed."
    messages, images = calls[0]
    content = messages[0]["content"]
    assert [c["type"] for c in content] == ["image", "image", "text"] and len(images) == 2
    assert traj.instruction in content[-1]["text"]
    gen.generate(traj, len(traj) - 1)
    assert len(calls[-1][1]) == 1  # last step, no final frame: before only
    th.PolicyThoughtGenerator(fake, final_frame_fn=th.gui_sim_final_frame).generate(traj, len(traj) - 1)
    assert len(calls[-1][1]) == 2 and np.array_equal(
        calls[-1][1][1], draw_corner_label(replay(traj)[1][-1], "after")
    )
    with pytest.raises(TypeError, match="expected str"):
        th.PolicyThoughtGenerator(lambda m, i: 3).generate(traj, 0)
    with pytest.raises(TypeError, match="callable"):
        th.PolicyThoughtGenerator("not a function")


# ---- the OpenAI-compatible client against a loopback server --------------------------------------------------


class _Server:
    """Chat-completions on 127.0.0.1: records requests, plays a script of failures, then answers."""

    def __init__(self):
        self.lock = threading.Lock()
        self.requests: list[dict] = []
        self.script: list[tuple] = []  # (status, headers, body, delay_s) consumed one per request
        self.delay_s = 0.0
        self.epoch = 0  # requests of an earlier test (a slow one still sleeping) do not count as in flight
        self.inflight: dict[int, int] = {}
        self.max_inflight = 0
        srv = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *a):  # keep test output quiet
                pass

            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                with srv.lock:
                    srv.requests.append(
                        {
                            "path": self.path,
                            "headers": {k.lower(): v for k, v in self.headers.items()},
                            "body": json.loads(body),
                        }
                    )
                    step = srv.script.pop(0) if srv.script else None
                    epoch = srv.epoch
                    srv.inflight[epoch] = srv.inflight.get(epoch, 0) + 1
                    srv.max_inflight = max(srv.max_inflight, srv.inflight[srv.epoch])
                try:
                    status, headers, payload, delay = step or (200, {}, None, srv.delay_s)
                    time.sleep(delay)
                    if payload is None:
                        text = json.loads(body)["messages"][0]["content"][0]["text"]
                        payload = json.dumps(
                            {
                                "choices": [
                                    {
                                        "message": {
                                            "role": "assistant",
                                            "content": f"I act on step {len(text) % 97}.\n",
                                        }
                                    }
                                ]
                            }
                        )
                    if payload == "ECHO_AUTH":
                        payload = "bad key: " + self.headers.get("Authorization", "")
                    raw = payload.encode()
                    self.send_response(status)
                    for k, v in headers.items():
                        self.send_header(k, v)
                    self.send_header("Content-Length", str(len(raw)))
                    self.end_headers()
                    self.wfile.write(raw)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (timeout test)
                finally:
                    with srv.lock:
                        srv.inflight[epoch] -= 1

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def reset(self):
        with self.lock:
            self.requests.clear()
            self.script.clear()
            self.delay_s = 0.0
            self.epoch += 1
            self.max_inflight = 0


@pytest.fixture(scope="module")
def server():
    s = _Server()
    yield s
    s.httpd.shutdown()
    s.httpd.server_close()


@pytest.fixture
def client_env(server, tmp_path, monkeypatch):
    server.reset()
    monkeypatch.setenv(KEY_ENV, SECRET)

    def make(**kw):
        cfg = dict(
            base_url=server.url,
            model="gpt-test",
            api_key_env=KEY_ENV,
            cache_dir=str(tmp_path / "cache"),
            timeout_s=5.0,
            max_retries=3,  # the SDK's backoff: 0.5 s, 1 s, 2 s (less jitter); the tests need one retry
        )
        final_frame_fn = kw.pop("final_frame_fn", None)
        cfg.update(kw)
        return tc.OpenAIChatThoughtGenerator(tc.OpenAIChatConfig(**cfg), final_frame_fn=final_frame_fn)

    return make


def _all_bytes(root) -> bytes:
    out = b""
    for d, _, files in os.walk(root):
        for f in files:
            with open(os.path.join(d, f), "rb") as fh:
                out += fh.read()
    return out


def test_client_contract_cache_and_key_hygiene(server, client_env, gui_trajs, tmp_path):
    traj = gui_trajs[0]
    gen = client_env()
    thought = gen.generate(traj, 0)
    assert thought.startswith("I act on step") and "\n" not in thought
    (req,) = server.requests
    assert req["path"] == "/v1/chat/completions"
    assert req["headers"]["authorization"] == f"Bearer {SECRET}"
    body = req["body"]
    assert body["model"] == "gpt-test" and body["max_tokens"] == 200 and body["temperature"] == 0.0
    content = body["messages"][0]["content"]
    assert [c["type"] for c in content] == ["text", "image_url", "image_url"]
    url = content[1]["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    png = np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB"))
    assert np.array_equal(png, draw_corner_label(traj.steps[0].image, "before"))
    # a second generator over the same cache makes no new call
    again = client_env()
    assert again.generate(traj, 0) == thought and len(server.requests) == 1
    assert again.stats["cache_hits"] == 1 and again.stats["http_calls"] == 0
    assert SECRET.encode() not in _all_bytes(tmp_path / "cache")
    assert SECRET not in repr(gen) and SECRET not in repr(gen.config)
    assert SECRET not in gen._client.api_key  # the SDK client never holds the key: it goes per request
    # api_key_env=None sends no Authorization header at all
    client_env(api_key_env=None, cache_dir=str(tmp_path / "cache_nokey")).generate(traj, 0)
    assert len(server.requests) == 2 and "authorization" not in server.requests[-1]["headers"]


def test_client_retries_500_then_succeeds(server, client_env, gui_trajs, caplog):
    server.script = [(500, {}, json.dumps({"error": "boom"}), 0.0)]
    gen = client_env()
    with caplog.at_level(logging.DEBUG):  # every logger, the SDK's and the HTTP library's included
        assert gen.generate(gui_trajs[0], 1)
    assert len(server.requests) == 2 and gen.stats["retries"] == 1 and gen.stats["http_calls"] == 2
    ours = [r for r in caplog.records if r.name == "navimaster_jax.data.thought_client"]
    assert len(ours) == 1 and ours[0].levelno == logging.WARNING  # one warning per retry
    assert SECRET not in caplog.text


@pytest.mark.parametrize(
    "http_date", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["seconds", "http_date"]
)
def test_client_honours_retry_after_on_429(server, client_env, gui_trajs, http_date):
    # an HTTP date has whole seconds: time + 3 s is 2 to 3 s away when written, > 0.9 s when the client
    # reads it even on a loaded machine
    value = email.utils.formatdate(time.time() + 3, usegmt=True) if http_date else "1"
    server.script = [(429, {"Retry-After": value}, "{}", 0.0)]
    gen = client_env()
    t0 = time.monotonic()
    assert gen.generate(gui_trajs[0], 1)
    # the SDK's own first backoff is at most 0.5 s, so only Retry-After explains the wait
    assert time.monotonic() - t0 >= 0.9 and len(server.requests) == 2 and gen.stats["retries"] == 1


def test_client_times_out_and_reports_without_the_key(server, client_env, gui_trajs, caplog):
    server.delay_s = 1.0
    gen = client_env(timeout_s=0.2, max_retries=1)
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING), pytest.raises(tc.ThoughtGenerationError, match="timed out") as e:
        gen.generate(gui_trajs[0], 1)
    assert time.monotonic() - t0 < 3.0 and len(server.requests) == 2
    assert "2 attempts" in str(e.value) and SECRET not in str(e.value) and SECRET not in caplog.text
    assert gen.stats["generated"] == 0  # nothing cached for a failure


def test_client_non_retryable_error_scrubs_an_echoed_key(server, client_env, gui_trajs):
    server.script = [(401, {}, "ECHO_AUTH", 0.0)]
    gen = client_env()
    with pytest.raises(tc.ThoughtGenerationError, match="HTTP 401") as e:
        gen.generate(gui_trajs[0], 1)
    assert SECRET not in str(e.value) and "***" in str(e.value) and len(server.requests) == 1


def test_client_malformed_reply_and_missing_key(server, client_env, gui_trajs, monkeypatch):
    server.script = [(200, {}, "not json at all", 0.0)]
    with pytest.raises(tc.ThoughtGenerationError, match="malformed reply"):
        client_env().generate(gui_trajs[0], 1)
    monkeypatch.delenv(KEY_ENV)
    with pytest.raises(tc.ThoughtGenerationError, match=KEY_ENV):
        client_env().generate(gui_trajs[1], 0)


def test_client_bounded_concurrency_and_resumable_run(server, client_env, gui_trajs, tmp_path):
    server.delay_s = 0.05
    gen = client_env(max_concurrency=2)
    progress = str(tmp_path / "progress.jsonl")
    out = list(gen.iter_annotate(gui_trajs, progress_path=progress))
    n_steps = sum(len(t) for t in gui_trajs)
    assert [t.episode_id for t in out] == [t.episode_id for t in gui_trajs]
    assert all(s.thought for t in out for s in t.steps) and len(server.requests) == n_steps
    assert server.max_inflight == 2  # concurrent, and never more than max_concurrency
    assert tc.read_progress(progress) == {(t.source, t.episode_id) for t in gui_trajs}
    with open(progress, "a") as f:
        f.write('{"source": "gui_sim", "episo')  # a torn line from a crash is ignored
    assert len(tc.read_progress(progress)) == len(gui_trajs)
    resumed = client_env(max_concurrency=2)
    again = resumed.annotate(gui_trajs)
    assert len(server.requests) == n_steps and resumed.stats["cache_hits"] == n_steps
    assert [s.thought for t in again for s in t.steps] == [s.thought for t in out for s in t.steps]


def test_config_validation_names_the_field_and_never_echoes_a_key(tmp_path):
    with pytest.raises(ValueError, match="base_url"):
        tc.OpenAIChatConfig(base_url="ftp://x", cache_dir=str(tmp_path))
    with pytest.raises(ValueError, match="api_key_env") as e:
        tc.OpenAIChatConfig(api_key_env=SECRET, cache_dir=str(tmp_path))
    assert SECRET not in str(e.value)
    with pytest.raises(ValueError, match="max_concurrency"):
        tc.OpenAIChatConfig(max_concurrency=0, cache_dir=str(tmp_path))
    cfg = tc.OpenAIChatConfig(cache_dir=str(tmp_path))
    assert dataclasses.replace(cfg, model="m2").model == "m2"
    body = {"model": "a", "messages": [], "max_tokens": 1, "temperature": 0.0}
    assert tc.request_hash(body) == tc.request_hash(dict(reversed(body.items())))
    assert tc.request_hash(body) != tc.request_hash({**body, "model": "b"})


def test_annotate_dataset_is_resumable_and_uses_the_final_frame(server, client_env, gui_trajs, tmp_path):
    src, dst = tmp_path / "src", tmp_path / "dst"
    with DatasetWriter(src) as w:
        for t in gui_trajs[:2]:
            w.append(t)
    counts = th.annotate_dataset(th.TemplateThoughtGenerator(), src, dst)
    assert counts == {"written": 2, "skipped_existing": 0}
    stored = list(read_dataset(dst))
    assert all(s.thought for t in stored for s in t.steps)
    assert th.annotate_dataset(th.TemplateThoughtGenerator(), src, dst) == {
        "written": 0,
        "skipped_existing": 2,
    }
    # the client, with the simulator's final frame as the last step's after-screenshot
    gen = client_env(final_frame_fn=th.gui_sim_final_frame)
    th.annotate_dataset(gen, src, tmp_path / "dst2", window=1)
    n_steps = sum(len(t) for t in gui_trajs[:2])
    assert len(server.requests) == n_steps
    assert all(len(r["body"]["messages"][0]["content"]) == 3 for r in server.requests)  # text, before, after


@pytest.mark.slow
def test_policy_generator_from_our_flax_policy(tmp_path):
    from navimaster_jax.models.policy import Policy
    from navimaster_jax.models.standin import write_standin

    policy = Policy.from_pretrained(write_standin(str(tmp_path / "m"), preset="tiny", seed=0))
    gen = th.PolicyThoughtGenerator.from_policy(policy, max_new_tokens=6)
    traj = _embodied_traj()
    first = gen.generate(traj, 0)
    assert isinstance(first, str) and "\n" not in first
    assert gen.generate(traj, 0) == first  # greedy: the same thought again
