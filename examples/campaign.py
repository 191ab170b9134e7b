#!/usr/bin/env python3
"""Fly a campaign (N trials from the validator's reset starts) with the Python client and
print each trial beside its two predictions.

    pip install ./clients/python
    python3 examples/campaign.py --url http://127.0.0.1:8080 --trials 3
"""
import argparse

from dacoop_client import ApiError, Client


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default="http://127.0.0.1:8080")
    p.add_argument("--token")
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--seed", type=int)
    p.add_argument("--policy")
    a = p.parse_args()
    with Client(a.url, token=a.token) as gw:
        try:
            c = gw.create_campaign(trials=a.trials, seed=a.seed, policy=a.policy)
            print(f"campaign {c.id}: {c.trials_planned} trials")
            c.wait(timeout=a.trials * 200 + 300)
        except ApiError as e:
            raise SystemExit(f"{e.status} {e.code}: {e.message}")
        print(f"{c.status}: {c.successes}/{c.counted} captured "
              f"(95 % interval {c.success_ci95[0]:.2f}-{c.success_ci95[1]:.2f})")
        print("trial  flown      ideal      lagged     capture s")
        for t in c.trials:
            ideal = t.predicted.ideal.outcome if t.predicted else "-"
            lagged = t.predicted.lagged.outcome if t.predicted else "-"
            print(f"{t.trial:5}  {t.outcome or '-':10} {ideal:10} {lagged:10} {t.capture_time_s or '-'}")


if __name__ == "__main__":
    main()
