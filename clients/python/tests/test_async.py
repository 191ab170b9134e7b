"""The asyncio twin: a mission commanded while the live stream is watched."""

import asyncio

from dacoop_client import ApiError, AsyncClient


def test_an_async_script_watches_the_stream_while_its_mission_flies(server):
    async def script():
        async with AsyncClient(server.url) as gw:
            m = await gw.create_mission(max_duration_s=20, seed=2)
            await m.start()
            phases = []

            async def watch():
                async for f in gw.live(hz=10):
                    if f.mission is not None and f.mission.id == m.id:
                        phases.append(f.mission.phase)
                        if f.mission.phase == "pursuing" and len(phases) > 3:
                            return

            await asyncio.wait_for(watch(), timeout=90)
            await m.wait(timeout=150)
            try:
                await gw.mission("nope")
            except ApiError as e:
                err = e
            return m, phases, err

    m, phases, err = asyncio.run(script())
    assert "pursuing" in phases
    assert m.ended and m.phase == "landed" and m.outcome is not None, m
    assert m.summary["outcome"] == m.outcome
    assert (err.status, err.code) == (404, "not_found")
