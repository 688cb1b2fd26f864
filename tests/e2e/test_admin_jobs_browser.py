"""The artifacts page in a real browser (Debian's headless Chromium): a calibration job started
from the history appears in its jobs table with its outcome and a link to the version it stored,
and that link opens the new calibration's page."""

from __future__ import annotations

import math
import sys
import time
from contextlib import ExitStack
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "services" / "admin"))
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
from admin_helpers import AdminServer
from viewstack import headless_chromium

from rewind.conformal import Calibration, CalibrationMode
from rewind.tide import TideSettings
from services.admin.settings import AdminSettings
from services.safeguard.model import ArtifactPin, SessionMeta, SessionMode, TraceEntry, TraceKind
from services.safeguard.store import Commit, MemorySessionStore

TOKEN = "page-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DIGEST = "ab" * 32
WAIT_S = 120


async def closed_session(
    store: MemorySessionStore, sid: str, cal: ArtifactPin, rng: np.random.Generator
) -> None:
    """A plain 40-step session closed into the history (what a safeguard writes)."""
    meta = SessionMeta(
        session_id=sid, robot_id="arm-1", policy_id="p", policy_digest=DIGEST,
        checkpoint_db=ArtifactPin("db", "1" * 64, "db"), calibration=cal, mode=SessionMode.MONITOR,
        overrides=(), created_unix_ms=int(time.time() * 1000),
    )  # fmt: skip
    rec = await store.create(meta, b"")
    version, summary = rec.version, rec.summary
    for t in range(40):
        tide = math.nan if t == 0 else float(rng.gamma(2.0, 0.01))
        summary = summary.after(failing=False, respawn=False, hold=False, tide=tide)
        entry = TraceEntry(t, TraceKind.ACT, tide, math.inf, False, (), 1000 + t, steady=True)
        version = await store.commit(sid, Commit(version, 1, None, summary, t, entry))
    await store.archive(sid)


async def test_the_artifacts_page_shows_a_calibration_job_and_links_its_version(tmp_path: Path) -> None:
    from selenium.webdriver.support.ui import WebDriverWait

    store = MemorySessionStore(ttl_s=600, trace_length=1000)
    admin = AdminServer(AdminSettings(data_dir=tmp_path / "admin", auth_token=TOKEN), session_store=store)
    with ExitStack() as exits:
        exits.callback(admin.stop)
        async with httpx.AsyncClient(base_url=admin.url, timeout=60) as c:
            first = Calibration(
                mode=CalibrationMode.POOLED, alpha=0.01, n_scores=0, threshold=math.inf, trim=0,
                tide=TideSettings(action_scale=np.ones(3, np.float32)), chunk_size=6, policy_digest=DIGEST,
            )  # fmt: skip
            r = await c.post(
                "/v1/calibrations/fleet/versions",
                files=[("files", ("calibration.json", first.to_json().encode(), "application/json"))],
                data={"alias": "monitor"},
                headers=AUTH,
            )
            assert r.status_code == 201, r.text
            pin = ArtifactPin("fleet", r.json()["version"], "fleet@monitor")
            rng = np.random.default_rng(0)
            ids = [f"{i:032x}" for i in range(4)]
            for sid in ids:
                await closed_session(store, sid, pin, rng)
                r = await c.put(f"/v1/sessions/history/{sid}/label", json={"label": "success"}, headers=AUTH)
                assert r.status_code == 200, r.text
            r = await c.post(
                "/v1/calibrations/fleet/builds",
                json={"sessions": ids, "mode": "pooled", "alpha": 0.05, "trim": 2},
                headers=AUTH,
            )
            assert r.status_code == 202, r.text
            job_id = r.json()["id"]

        driver = headless_chromium(exits)
        driver.get(f"{admin.url}/artifacts")
        wait = WebDriverWait(driver, WAIT_S, poll_frequency=0.2)
        row = wait.until(
            lambda d: d.find_elements(
                "css selector", f'#jobs tr[data-job="{job_id}"][data-status="succeeded"]'
            )
        )[0]
        assert "calibration-build" in row.text
        assert "from 4 successful session(s)" in row.text
        link = row.find_element("css selector", "a")
        version = link.get_attribute("href").rsplit("/", 1)[1]
        # The new version is listed with the others (the placeholder stays).
        wait.until(lambda d: d.find_elements("css selector", f'#calibrations tr[data-version="{version}"]'))
        assert len(driver.find_elements("css selector", '#calibrations tr[data-name="fleet"]')) == 2
        link.click()
        wait.until(lambda d: "pooled" in d.find_element("tag name", "main").text)
        assert version[:12] in driver.current_url
        severe = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert severe == []
