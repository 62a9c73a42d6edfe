"""Fuzzing a studio tab (issue #35): 12 000 random messages, from a seeded generator, go through
the tab's message handler (:class:`refnlos.studio.server.TabProtocol`, the code the server runs
for every message, with the real parser and a recording session) in-process.

Asserted for every message: no exception leaves the handler, exactly one answer (an ``ack``,
the loaded ``scene`` or a one-line ``error``), no answer echoes a server file (a secret CSV
is among the paths the generator names, in every spelling of ``segments_csv``), the scenes the
session gets are within the studio's limits, and the memory stays bounded (RSS growth after
the first 1 000 messages, the budget's reservations released). Runs in ~20-30 s on 2 shared
cores.
"""
from __future__ import annotations

import copy
import json
import os
import random
import sys
import time
from pathlib import Path


from refnlos import api
from refnlos.scene import dumps_toml
from refnlos.studio.budget import MemoryBudget
from refnlos.studio.protocol import (INLINE_OBJECT_TYPES, MAX_H_ENTRIES_STUDIO,
                                     MAX_SAMPLES_STUDIO, MAX_VOXELS_STUDIO, scene_to_message)
from refnlos.studio.server import TabProtocol

ROOT = Path(__file__).resolve().parents[2]
N_MESSAGES = 12_000
SECRET = "SECRET-ROW-7d1e"


def _rss() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class _Recorder:
    """The session side of a tab: records what the handler hands it."""

    def __init__(self):
        self.scenes = []
        self.accepted = 0
        self.views = 0
        self.stops = 0

    def submit_scene(self, seq, scene, received_at=None):
        self.accepted += 1
        self.scenes.append(scene)
        if len(self.scenes) > 50:
            del self.scenes[:25]

    def set_view(self, fluence, phase):
        assert isinstance(fluence, bool) and isinstance(phase, bool)
        self.views += 1

    def stop(self):
        self.stops += 1


class _Gen:
    """Random messages: mutated valid scenes, uploads (TOML and Flatland JSON), the other
    types with random fields, raw-text damage and random bytes."""

    def __init__(self, seed: int, secret_path: str):
        self.r = random.Random(seed)
        self.secret = secret_path
        self.bases = [scene_to_message(api.load_scene(n))
                      for n in ("Line", "Two boxes", "Lenses", "Three segments")]
        self.bunny = scene_to_message(api.load_scene("Bunny"))
        self.toml = [dumps_toml(api.load_scene(n)) for n in ("Line", "Two boxes")]
        self.flatland = [p.read_text(encoding="utf-8-sig") for p in sorted(
            (ROOT / "scenes/flatland/article_scenes").rglob("*.json"))[:6]]

    # -- values -------------------------------------------------------------------------
    def value(self, depth=0):
        r = self.r
        k = r.randrange(16 if depth < 2 else 12)
        if k == 0:
            return r.choice([0, 1, -1, 3, 64, 2 ** 31, 2 ** 63, -(2 ** 64), 10 ** 400, 10 ** 30])
        if k == 1:
            return r.choice([0.0, -0.0, 1e-300, 5e-324, 1e308, -1e308, 0.003, 1e-8, 0.5, 2e6])
        if k == 2:
            return r.uniform(-3, 3)
        if k == 3:
            return r.choice([True, False, None])
        if k == 4:
            return r.choice(["", "segments_csv", "Segments CSV", " segments-csv", "segment",
                             "segments", "diffuse", "mirror", "confocal", "exhaustive", "auto",
                             "phasor", "3 mm", "1e-300 m", "910x512", "../../etc/passwd",
                             "/dev/zero", self.secret, "\u0000", "é" * 10, "x" * 5000])
        if k == 5:
            return "".join(chr(r.randrange(1, 0x2FFF)) for _ in range(r.randrange(0, 30)))
        if k == 6:
            return [r.uniform(-2, 2) for _ in range(r.randrange(0, 5))]
        if k == 7:
            return [[r.uniform(-2, 2) for _ in range(4)] for _ in range(r.randrange(0, 40))]
        if k == 8:
            return {self.key(): self.value(depth + 1) for _ in range(r.randrange(0, 4))}
        if k == 9:
            return [self.value(depth + 1) for _ in range(r.randrange(0, 4))]
        if k == 10:
            return {"type": self.r.choice(["segments_csv", "Segments-CSV", "segments csv"]),
                    "path": self.secret}
        if k == 11:
            return r.randrange(-10, 10 ** 6)
        if k == 12:
            return [r.randrange(0, 70000), r.randrange(0, 70000)]
        return {"type": r.choice(INLINE_OBJECT_TYPES + ("blob", "SEGMENTS_CSV", 5)),
                "p0": self.value(depth + 1), "p1": [0.1, 0.2]}

    def key(self):
        return self.r.choice(["type", "path", "p0", "p1", "segments", "points", "center",
                              "radius_m", "material", "albedo", "n_bins", "delta_t_m",
                              "samples", "count", "resolution", "extent", "x", "", "é"])

    # -- scenes -----------------------------------------------------------------------------
    def mutate(self, d):
        r = self.r
        for _ in range(r.randrange(1, 4)):
            node, keys = d, []
            while isinstance(node, (dict, list)) and node and r.random() < 0.75:
                k = r.choice(list(node)) if isinstance(node, dict) else r.randrange(len(node))
                keys.append((node, k))
                node = node[k]
            if not keys:
                d[self.key()] = self.value()
                continue
            parent, k = keys[-1]
            op = r.randrange(5)
            if op == 0 and isinstance(parent, dict):
                del parent[k]
            elif op == 1 and isinstance(parent, dict):
                parent[self.key()] = self.value()
            elif op == 2 and isinstance(parent, list):
                parent.append(self.value())
            else:
                parent[k] = self.value()
        return d

    def scene_dict(self):
        base = self.bunny if self.r.random() < 0.02 else self.r.choice(self.bases)
        d = copy.deepcopy(base)
        if self.r.random() < 0.85:
            self.mutate(d)
        if self.r.random() < 0.1 and isinstance(d.get("objects", []), list):
            d.setdefault("objects", []).append(
                {"type": self.r.choice(["segments_csv", "Segments CSV", " segments_csv",
                                        "segments-csv", "sEgMeNtS__cSv"]),
                 "path": self.r.choice([self.secret, "/dev/zero", "/etc/passwd", "x.csv"])})
        return d

    # -- messages ---------------------------------------------------------------------------
    def message(self):
        r = self.r
        k = r.randrange(100)
        seq = r.choice([r.randrange(0, 1000), -1, 2 ** 53, True, "1", None, 1.5])
        if k < 45:
            return json.dumps({"type": "scene", "seq": seq if r.random() < 0.2 else 1,
                               "scene": self.scene_dict()})
        if k < 55:
            text = r.choice(self.toml)
            text = self.damage_text(text) if r.random() < 0.8 else text
            if r.random() < 0.1:
                text += f'\n[[objects]]\ntype = "Segments CSV"\npath = "{self.secret}"\n'
            return json.dumps({"type": "upload", "seq": 2, "text": text,
                               "filename": r.choice(["a.toml", "b.TOML", "../../x.toml",
                                                     "C:\\x\\y.toml", "a.exe", "", 5])})
        if k < 63:
            text = r.choice(self.flatland)
            text = self.damage_text(text) if r.random() < 0.9 else text
            return json.dumps({"type": "upload", "seq": 3, "filename": "f.json", "text": text})
        if k < 68:
            return json.dumps({"type": "open", "seq": 4, "name": r.choice(
                ["Line", "Bunny", "Lenses", "line", "../../etc/passwd", self.secret, 5, None,
                 ["Line"], {"a": 1}])})
        if k < 74:
            m = {"type": "view", "fluence": self.value(), "phase": r.choice([True, False])}
            if r.random() < 0.5:
                m["fluence"] = r.choice([True, False])
            return json.dumps(m)
        if k < 78:
            return r.choice(['{"type": "stop"}', '{"type": "stop", "x": 1}'])
        if k < 86:
            m = {"type": self.value(), self.key(): self.value()}
            return json.dumps(m)
        if k < 94:
            base = json.dumps({"type": "scene", "seq": 5, "scene": self.scene_dict()})
            return self.damage_text(base)
        if k < 97:
            return bytes(r.randrange(256) for _ in range(r.randrange(0, 64)))
        return r.choice(['{"type": [1]}', '{"type": "scene", "seq": ' + "9" * 5000 + "}",
                         "[" * 20_000, "{" * 5000, '"' + "a" * 1000, "null", "1e999", "-0",
                         '{"type": "view", "fluence": ' + "1" * 5000 + ', "phase": true}'])

    def damage_text(self, text):
        r = self.r
        op = r.randrange(6)
        i = r.randrange(len(text) + 1)
        if op == 0:
            return text[:i]
        if op == 1:
            return text[:i] + chr(r.randrange(1, 0x7F)) + text[i:]
        if op == 2:
            return text[:i] + text[i + r.randrange(1, 20):]
        if op == 3:
            return text[:i] + "1" * r.choice([20, 401, 1001, 5001]) + text[i:]
        if op == 4:
            return text.replace("0.", r.choice(["1e-300", "NaN", "-", "1e400", "0x"]), 1)
        return text[:i] + r.choice(['"', "]", "}", "[", "{", ",", ":", "=", "\n", "\\"]) + \
            text[i:]


def test_ten_thousand_random_messages_each_get_one_answer(tmp_path, capsys):
    secret = tmp_path / "secret.csv"
    secret.write_text(f"x1,y1,x2,y2\n0.1,0.2,0.3,{SECRET}\n")
    gen = _Gen(20260317, str(secret))
    replies = []
    session = _Recorder()
    budget = MemoryBudget(2 << 30)
    tab = TabProtocol(session, replies.append, budget)
    kinds = {}
    t0 = time.perf_counter()
    rss_warm = None
    for i in range(N_MESSAGES):
        raw = gen.message()
        n = len(replies)
        tab.handle(raw)                       # never raises
        assert len(replies) == n + 1, (i, raw[:200])
        rep = replies[-1]
        kinds[rep["type"]] = kinds.get(rep["type"], 0) + 1
        assert rep["type"] in ("ack", "error", "scene"), rep
        if rep["type"] == "error":
            assert isinstance(rep["message"], str) and rep["message"]
            assert "\n" not in rep["message"] and len(rep["message"]) <= 2000
            assert SECRET not in rep["message"]
        replies.clear() if len(replies) > 100 else None
        if i == 1000:
            rss_warm = _rss()
    elapsed = time.perf_counter() - t0
    rss_growth = _rss() - rss_warm
    err = capsys.readouterr().err
    unexpected = err.count("Traceback")
    print(f"{N_MESSAGES} messages in {elapsed:.1f} s: {kinds}; scenes accepted "
          f"{session.accepted}, views {session.views}, stops "
          f"{session.stops}; RSS growth after message 1000: {rss_growth >> 20} MiB; "
          f"unexpected exceptions logged: {unexpected}", file=sys.__stdout__)
    assert tab.handled == N_MESSAGES
    assert kinds.get("error", 0) > N_MESSAGES // 3 and kinds.get("ack", 0) > N_MESSAGES // 20
    assert kinds.get("scene", 0) > 50 and session.accepted > 300
    for s in session.scenes:   # what the session got is within the studio's limits
        assert s.capture.samples <= MAX_SAMPLES_STUDIO
        if s.is_nlos:
            nx, ny = s.reconstruction.resolution
            assert nx * ny <= MAX_VOXELS_STUDIO
            assert s.spads.count * s.capture.n_bins <= MAX_H_ENTRIES_STUDIO
    assert budget.used == 0
    assert rss_growth < 150 << 20
    assert SECRET not in err
    assert elapsed < 120
