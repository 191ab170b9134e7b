"""A campaign of two trials flown through the client: its per-trial table beside the
predictions."""

from dacoop_client import Client


def test_a_campaign_of_two_trials_reports_each_trial(server):
    with Client(server.url) as gw:
        c = gw.create_campaign(trials=2, seed=7)
        assert c.trials_planned == 2 and len(c.trials) == 2
        assert c.status in ("predicting", "flying")
        assert any(b.id == c.id for b in gw.campaigns())
        c.wait(timeout=400)
        assert c.status == "completed", c.data
        assert [t.trial for t in c.trials] == [0, 1]
        for t in c.trials:
            assert t.outcome in ("captured", "timeout", "collision"), t
            assert t.predicted is not None
            assert t.predicted.ideal.outcome in ("captured", "timeout", "collision")
            assert t.predicted.lagged.steps > 0
        assert c.counted == 2
        assert c.successes == sum(t.outcome == "captured" for t in c.trials)
        assert c.success_rate == c.successes / 2
        # Each trial is a mission of its own, with its recording, listed among the
        # missions with its campaign's id.
        flown = c.missions()
        assert [m.id for m in flown] == [t.mission for t in c.trials]
        assert all(m.ended and m.recording and m.campaign == c.id for m in flown)
        assert [m.params.episode for m in flown] == [0, 1]
        assert all(m.outcome == t.outcome for m, t in zip(flown, c.trials))
        listed = [m.id for m in gw.missions() if m.campaign == c.id]
        assert listed == [t.mission for t in reversed(c.trials)], "newest first"
        names = {r.id for r in gw.recordings()}
        assert all(m.recording in names for m in flown)
