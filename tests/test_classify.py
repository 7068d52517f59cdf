"""Job classifier: default model, file format, request signals, reclassification, async API."""

from __future__ import annotations

import asyncio
import itertools
import json
import threading
from pathlib import Path

import numpy as np
import pytest

from daemon.classify.client_history import ClientHistory
from daemon.classify.confusion import (
    DEFAULT_CONFUSION,
    SHAREGPT_CLASS_SHARES,
    measured_confusion,
    metrics,
    sample_predicted,
)
from daemon.classify.dataset import DataError, Example, labels, load_examples
from daemon.classify.features import RequestFeatures
from daemon.classify.interface import (
    AsyncClassifier,
    ClassProbs,
    RequestClassifier,
    apply_max_tokens,
)
from daemon.classify.length_rule import LengthRuleClassifier
from daemon.classify.reclassify import Reclassifier, outgrown_class
from daemon.classify.tfidf import (
    DEFAULT_MODEL_PATH,
    TfidfClassifier,
    TfidfOptions,
    finalize,
    read_model_dict,
    train_tfidf,
    write_model_dict,
)
from daemon.cli import main
from daemon.config import ClassifierConfig
from daemon.job_classes import JobClass

VAL = (
    Path(__file__).resolve().parents[1]
    / ".."
    / "shared"
    / "data"
    / "sharegpt-prompts"
    / "val.jsonl"
)


def _toy_examples() -> list[Example]:
    out = []
    for i in range(30):
        out.append(Example(f"what is {i} plus {i}?", 20 + i))
        out.append(Example(f"explain topic number {i} briefly", 150 + i))
        out.append(Example(f"write a long essay about subject {i} in detail", 600 + i))
    return out


class FixedModel:
    """Returns the same probabilities for every request."""

    def __init__(self, p, name="fixed"):
        self.p = np.asarray(p, dtype=float)
        self.name = name

    def predict_proba(self, batch):
        return np.tile(self.p, (len(batch), 1))


# --- default classifier ------------------------------------------------------------------------


def test_shipped_model_reproduces_training_time_predictions():
    clf = TfidfClassifier.load()
    check = clf.meta["self_check"]
    got = clf.predict_text(check["prompts"])
    np.testing.assert_allclose(got, np.array(check["probs"]), atol=2e-6)
    again = TfidfClassifier.load().predict_text(check["prompts"])
    assert np.array_equal(got, again)  # deterministic across loads, bit for bit
    assert np.array_equal(got, clf.predict_text(check["prompts"]))
    assert DEFAULT_MODEL_PATH.stat().st_size < 5 * 1024 * 1024


def test_shipped_model_metadata_is_honest():
    meta = TfidfClassifier.load().meta
    val = meta["val_metrics"]
    cm = np.array(val["confusion"])
    assert cm.shape == (3, 3) and cm.sum() == val["n"]
    assert val["accuracy"] == pytest.approx(np.trace(cm) / cm.sum())
    assert meta["train"]["n"] == sum(meta["train"]["class_counts"])


@pytest.mark.skipif(not VAL.is_file(), reason="shared ShareGPT val split not present")
def test_shipped_model_val_accuracy_matches_metadata():
    ex = load_examples(VAL)
    clf = TfidfClassifier.load()
    m = metrics(labels(ex), clf.predict_text([e.prompt for e in ex]).argmax(axis=1))
    assert m["confusion"] == clf.meta["val_metrics"]["confusion"]
    assert m["accuracy"] >= 0.55


@pytest.mark.parametrize("suffix", [".npz", ".json"])
def test_tfidf_file_round_trip_without_pickle(tmp_path, suffix):
    ex = _toy_examples()
    model = train_tfidf([e.prompt for e in ex], labels(ex), TfidfOptions(min_df_chars=2))
    finalize(model, None)
    path = write_model_dict(model, tmp_path / f"m{suffix}")
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:  # would raise on any object array
            assert all(z[k].dtype != object for k in z.files)
    a = TfidfClassifier(model)
    b = TfidfClassifier(read_model_dict(path))
    texts = ["what is 3 plus 3?", "write a long essay about cats in detail", "hello"]
    np.testing.assert_allclose(a.predict_text(texts), b.predict_text(texts), atol=1e-6)
    # it learned the toy task
    assert list(b.predict_text(texts[:2]).argmax(axis=1)) == [0, 2]


def test_tfidf_refuses_foreign_file(tmp_path):
    ex = _toy_examples()
    model = train_tfidf([e.prompt for e in ex], labels(ex), TfidfOptions(use_chars=False))
    model["meta"]["format"] = "something-else"
    with pytest.raises(ValueError, match="coolserve-tfidf-lr"):
        TfidfClassifier(model)
    with pytest.raises(ValueError, match=r"\.npz or \.json"):
        write_model_dict(model, tmp_path / "m.pkl")
    with pytest.raises(FileNotFoundError):
        TfidfClassifier.load(tmp_path / "missing.npz")


# --- request signals ---------------------------------------------------------------------------


def test_max_tokens_is_a_hard_bound_with_truncation():
    p = np.array([0.2, 0.3, 0.5])
    np.testing.assert_allclose(apply_max_tokens(p, 50), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(apply_max_tokens(p, 99), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(apply_max_tokens(p, 100), [0.2, 0.8, 0.0])
    np.testing.assert_allclose(apply_max_tokens(p, 349), [0.2, 0.8, 0.0])
    np.testing.assert_allclose(apply_max_tokens(p, 350), p)
    np.testing.assert_allclose(apply_max_tokens(p, None), p)
    rc = RequestClassifier(FixedModel([0.1, 0.2, 0.7]))
    got = rc.classify(RequestFeatures("write a novel", max_tokens=64))
    assert got.predicted == JobClass.S and got.m == 0.0 and got.l == 0.0
    assert rc.classify(RequestFeatures("write a novel", max_tokens=200)).predicted == JobClass.M


def test_client_history_learns_online_and_is_per_client():
    hist = ClientHistory(k_half=4.0, decay=1.0)
    rc = RequestClassifier(FixedModel([0.6, 0.3, 0.1]), hist)
    req_a = RequestFeatures("hi", client_id="a")
    assert rc.classify(req_a).predicted == JobClass.S
    assert rc.classify(req_a).source == "fixed"
    weights = []
    for _ in range(12):
        rc.observe("a", 900)  # client a always gets long replies
        weights.append(hist.weight("a"))
    assert all(w2 > w1 for w1, w2 in itertools.pairwise(weights))
    got = rc.classify(req_a)
    assert got.predicted == JobClass.L and got.source == "fixed+history"
    assert rc.classify(RequestFeatures("hi", client_id="b")).predicted == JobClass.S
    assert rc.classify(RequestFeatures("hi")).predicted == JobClass.S
    assert hist.weight("a") == pytest.approx(12 / 16)


def test_client_history_forgets_and_is_bounded():
    hist = ClientHistory(k_half=1.0, decay=0.5, max_clients=2)
    for _ in range(10):
        hist.observe("x", 900)
    hist.observe("x", 10)
    c = hist.counts("x")
    assert c[0] == 1.0 and c[2] < 1.0  # recent short reply outweighs decayed long history
    hist.observe("y", 10)
    hist.observe("z", 10)
    assert len(hist) == 2 and hist.counts("x").sum() == 0  # least recently seen dropped
    with pytest.raises(ValueError):
        ClientHistory(decay=0.0)


def test_features_from_openai_bodies():
    chat = {
        "model": "llama",
        "max_tokens": 64,
        "messages": [
            {"role": "system", "content": "be brief"},
            {"role": "user", "content": "first"},
            {"role": "assistant", "content": "ok"},
            {"role": "user", "content": [{"type": "text", "text": "second question"}]},
        ],
    }
    f = RequestFeatures.from_openai_body("/v1/chat/completions", chat, client_id="c1")
    assert f.text == "second question" and f.max_tokens == 64 and f.n_messages == 4
    assert f.model == "llama" and f.client_id == "c1"
    g = RequestFeatures.from_openai_body("/v1/completions", {"prompt": ["abc"], "max_tokens": True})
    assert g.text == "abc" and g.max_tokens is None


def test_class_probs_combine_with_known_context():
    p = ClassProbs(0.5, 0.3, 0.2)
    assert p.predicted == JobClass.S
    assert p.job_class(100) == JobClass.S
    assert p.job_class(300) == JobClass.M
    assert p.job_class(2000) == JobClass.L
    np.testing.assert_allclose(p.job_class_probs(300), [0.0, 0.8, 0.2])
    assert ClassProbs(0.4, 0.4, 0.2).predicted == JobClass.M  # ties go to the longer class


# --- reclassification --------------------------------------------------------------------------


def test_reclassifier_raises_a_job_that_outgrows_its_class():
    rc = Reclassifier()
    assert rc.start("j", context_tokens=40, predicted_gen=JobClass.S) == JobClass.S
    assert rc.on_tokens("j", 99) is None
    assert rc.on_tokens("j", 100) == JobClass.M
    assert rc.on_tokens("j", 200) is None
    assert rc.on_tokens("j", 350) == JobClass.L
    assert rc.on_tokens("j", 50) is None  # never lowered
    assert rc.finish("j") == JobClass.L and len(rc) == 0
    # context 300 already makes the job M: crossing 100 generated tokens changes nothing
    assert rc.start("k", 300, JobClass.S) == JobClass.M
    assert rc.on_tokens("k", 150) is None
    assert rc.on_tokens("k", 400) == JobClass.L
    with pytest.raises(KeyError):
        rc.on_tokens("nope", 1)
    assert outgrown_class(JobClass.L, 5) == JobClass.L


# --- async front end ---------------------------------------------------------------------------


class GatedModel:
    """Blocks its worker thread until ``gate`` is set: a deliberately slow classifier."""

    name = "gated"

    def __init__(self):
        self.gate = threading.Event()

    def predict_proba(self, batch):
        if not self.gate.wait(timeout=10):
            raise RuntimeError("gate never opened: the event loop was blocked")
        return np.tile([0.2, 0.5, 0.3], (len(batch), 1))


async def test_slow_classifier_never_blocks_the_event_loop():
    model = GatedModel()
    ac = AsyncClassifier(RequestClassifier(model), batch_window_s=0.0)
    ticks = 0

    async def heartbeat():
        nonlocal ticks
        while ticks < 20:
            await asyncio.sleep(0.001)
            ticks += 1
        model.gate.set()  # only a running event loop can open the gate

    hb = asyncio.create_task(heartbeat())
    got = await asyncio.wait_for(ac.classify(RequestFeatures("hello")), timeout=10)
    await hb
    assert ticks == 20 and got.predicted == JobClass.M
    ac.close()


async def test_requests_arriving_together_are_batched():
    rc = RequestClassifier(FixedModel([0.1, 0.1, 0.8]))
    ac = AsyncClassifier(rc, batch_window_s=0.05, max_batch=4)
    res = await asyncio.gather(*(ac.classify(RequestFeatures(f"q{i}")) for i in range(10)))
    assert len(res) == 10 and all(r.predicted == JobClass.L for r in res)
    assert sorted(rc.stats.sizes) == [2, 4, 4]
    one = await ac.classify(RequestFeatures("alone"))
    assert one.predicted == JobClass.L and rc.stats.sizes[-1] == 1
    ac.close()


async def test_window_zero_batches_by_the_workers_pace():
    """batch_window_s=0: no timer; a request finding the worker idle goes at the loop's next
    turn; the ones arriving while its batch runs go together as the next batch."""
    model = GatedModel()
    rc = RequestClassifier(model)
    ac = AsyncClassifier(rc, batch_window_s=0.0, max_batch=32)
    first = asyncio.create_task(ac.classify(RequestFeatures("first")))
    await asyncio.sleep(0.01)  # its batch of one is on the worker, held at the gate
    rest = [asyncio.create_task(ac.classify(RequestFeatures(f"q{i}"))) for i in range(5)]
    await asyncio.sleep(0.01)
    assert not any(t.done() for t in rest) and len(ac._pending) == 5  # wait for the worker
    model.gate.set()
    got = await asyncio.wait_for(asyncio.gather(first, *rest), timeout=10)
    assert len(got) == 6 and rc.stats.sizes == [1, 5]
    together = await asyncio.gather(*(ac.classify(RequestFeatures(f"t{i}")) for i in range(3)))
    assert len(together) == 3 and rc.stats.sizes[-1] == 3  # same loop turn: one batch
    ac.close()


async def test_model_failure_falls_back_or_propagates():
    class Broken:
        name = "broken"

        def predict_proba(self, batch):
            raise RuntimeError("boom")

    ac = AsyncClassifier(RequestClassifier(Broken(), fallback=LengthRuleClassifier()))
    got = await ac.classify(RequestFeatures("hello there"))
    assert got.source == "length" and ac.stats.fallbacks == 1
    ac2 = AsyncClassifier(RequestClassifier(Broken()))
    with pytest.raises(RuntimeError, match="boom"):
        await ac2.classify(RequestFeatures("x"))
    ac.close()
    ac2.close()


async def test_build_classifier_from_config():
    from daemon.classify.factory import build_classifier

    ac = build_classifier(ClassifierConfig())
    p = await ac.classify(RequestFeatures("What is 2+2?", max_tokens=10, client_id="z"))
    assert p.predicted == JobClass.S and abs(p.s + p.m + p.l - 1) < 1e-9
    assert ac.name == "tfidf"
    ac.close()
    with pytest.raises(ValueError, match="model_path"):
        build_classifier(ClassifierConfig(kind="transformer"))
    assert build_classifier(ClassifierConfig(kind="length")).name == "length"


# --- measured confusion ------------------------------------------------------------------------


def test_measured_confusion_of_each_kind(tmp_path):
    m = measured_confusion(ClassifierConfig())
    assert m.shape == (3, 3)
    np.testing.assert_allclose(m.sum(axis=1), 1.0)
    shipped = np.array(TfidfClassifier.load().meta["val_metrics"]["confusion"], dtype=float)
    np.testing.assert_allclose(m, shipped / shipped.sum(axis=1, keepdims=True))
    np.testing.assert_allclose(measured_confusion().sum(axis=1), 1.0)
    empty = tmp_path / "model"
    empty.mkdir()
    no_meta = measured_confusion(ClassifierConfig(kind="transformer", model_path=str(empty)))
    np.testing.assert_allclose(no_meta, DEFAULT_CONFUSION)
    assert float(SHAREGPT_CLASS_SHARES @ np.diag(DEFAULT_CONFUSION)) == pytest.approx(
        0.55, abs=0.01
    )
    length = measured_confusion(ClassifierConfig(kind="length"))
    np.testing.assert_allclose(length.sum(axis=1), 1.0)


def test_sample_predicted_follows_the_confusion_row():
    rng = np.random.default_rng(0)
    draws = np.array([sample_predicted(2, DEFAULT_CONFUSION, rng) for _ in range(4000)])
    share = np.bincount(draws, minlength=3) / len(draws)
    np.testing.assert_allclose(share, DEFAULT_CONFUSION[2], atol=0.03)


# --- data and CLI ------------------------------------------------------------------------------


def _write_jsonl(path: Path, ex: list[Example]) -> Path:
    path.write_text(
        "".join(
            json.dumps(
                {
                    "id": f"c{i // 3}_{i % 3}",
                    "prompt": e.prompt,
                    "generated_tokens": e.generated_tokens,
                }
            )
            + "\n"
            for i, e in enumerate(ex)
        )
    )
    return path


def test_bad_data_file_names_the_line(tmp_path):
    p = tmp_path / "bad.jsonl"
    p.write_text('{"prompt": "a", "generated_tokens": 3}\n{"prompt": "b"}\n')
    with pytest.raises(DataError, match=r"bad.jsonl:2"):
        load_examples(p)
    with pytest.raises(DataError, match="does not exist"):
        load_examples(tmp_path / "none.jsonl")


def test_cli_train_tfidf_then_eval_json(tmp_path, capsys):
    data = _write_jsonl(tmp_path / "train.jsonl", _toy_examples())
    out = tmp_path / "m.npz"
    assert main(["classifier", "train", "--data", str(data), "--out", str(out), "--json"]) == 0
    capsys.readouterr()
    rc = main(
        ["classifier", "eval", "--data", str(data), "--model", str(out), "--simulate", "--json"]
    )
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ("accuracy", "macro_f1", "confusion", "latency_p50_ms", "latency_p99_ms"):
        assert k in res
    assert res["accuracy"] > 0.9 and np.array(res["confusion"]).shape == (3, 3)
    assert res["simulated_max_tokens"]["simulated"] is True
    sim = res["simulated_client_history"]
    assert sim["repeat_requests"] == 60  # 30 clients x 3 turns, first turn unseen
    assert main(["classifier", "predict", "hello", "--model", str(out), "--max-tokens", "50"]) == 0
    assert "'predicted': 'S'" in capsys.readouterr().out
    assert main(["classifier", "eval", "--data", str(tmp_path / "no.jsonl"), "--json"]) == 2
    assert (
        main(["classifier", "eval", "--data", str(data), "--model", str(tmp_path / "x.npz")]) == 2
    )


@pytest.mark.parametrize(
    "line,message",
    [
        (b'{"prompt": "a", "generated_tokens": -5}', "'generated_tokens' must be a non-negative"),
        (b'{"prompt": "a", "generated_tokens": 2.9}', "integer, got 2.9"),
        (b'{"prompt": "a", "generated_tokens": Infinity}', "integer, got Infinity"),
        (b'{"prompt": "a", "generated_tokens": NaN}', "integer, got NaN"),
        (b'{"prompt": "a", "generated_tokens": true}', "integer, got true"),
        (b'{"prompt": "a", "generated_tokens": "12"}', 'integer, got "12"'),
        (b'{"prompt": "a", "generated_tokens": 3, "prompt_tokens": -1}', "'prompt_tokens' must"),
        (b'{"prompt": 7, "generated_tokens": 3}', "'prompt' must be a string"),
        (b'["prompt", "generated_tokens"]', "expected a JSON object"),
        (b'{"prompt": "\xff", "generated_tokens": 3}', "not UTF-8 text"),
        (b"{", "not JSON"),
    ],
)
def test_bad_example_values_are_refused_with_the_line(tmp_path, line, message):
    p = tmp_path / "bad.jsonl"
    p.write_bytes(b'{"prompt": "a", "generated_tokens": 3.0}\n' + line + b"\n")
    with pytest.raises(DataError, match=rf"bad.jsonl:2: .*{message}"):
        load_examples(p)
    assert load_examples(p, max_examples=1)[0].generated_tokens == 3


def test_cli_eval_flags_and_bad_model_file(tmp_path, capsys):
    data = _write_jsonl(tmp_path / "d.jsonl", _toy_examples()[:6])
    rc = main(["classifier", "eval", "--data", str(data), "--latency-examples", "0", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["n"] == 6 and res["latency_n"] == 0
    assert res["latency_p50_ms"] is None and res["cpu_p99_ms"] is None
    assert main(["classifier", "eval", "--data", str(data), "--max-examples", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["n"] == 2
    for flag, value in (("--max-examples", "0"), ("--latency-examples", "-3")):
        with pytest.raises(SystemExit) as e:
            main(["classifier", "eval", "--data", str(data), flag, value])
        assert e.value.code == 2 and f"argument {flag}: must be >=" in capsys.readouterr().err
    for name, body in (("g.json", b"garbage"), ("g.npz", b"garbage"), ("h.json", b"[1]")):
        bad = tmp_path / name
        bad.write_bytes(body)
        assert main(["classifier", "eval", "--data", str(data), "--model", str(bad)]) == 2
        assert f"classifier model file {bad}" in capsys.readouterr().err


def test_client_history_keeps_a_long_client_id_as_its_digest():
    from daemon.classify.client_history import ClientHistory

    h = ClientHistory()
    huge = "u" * 1_000_000  # the OpenAI user field, as large as a request body
    h.observe(huge, 500)
    assert h.counts(huge)[2] == 1.0 and len(h) == 1
    (key,) = h._counts
    assert key.startswith("sha256:") and len(key) < 80
    h.observe("alice", 5)
    assert "alice" in h._counts
