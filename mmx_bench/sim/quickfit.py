"""Quick fits that check a dataset is fit for the comparison (docs/design.md section 8).

    python -m mmx_bench.sim.quickfit DATA_DIR [--nets lidar_only single_camera] [--seconds 150]

Trains each network for a fixed wall-clock budget with the paper's balanced
sampling (plain torch loop, Adam), then reports the test MSE next to the MSE of
predicting the training mean, overall and in turns (|steer| > 0.33). A dataset is
fit when every network beats the mean by far and LiDAR-only beats a single camera.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np
import torch

from mmx_bench.data.module import DriveDataModule


def fit(dm: DriveDataModule, net_id: str, seconds: float, lr: float, seed: int) -> dict[str, float]:
    from mmx_bench.nets import create_network

    torch.manual_seed(seed)
    net = create_network(net_id)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    loader = dm.train_dataloader()
    t0, steps, epoch = time.perf_counter(), 0, 0
    net.train()
    while time.perf_counter() - t0 < seconds:
        loader.sampler.set_epoch(epoch)
        for batch in loader:
            loss = torch.nn.functional.mse_loss(net(batch["cams"], batch["lidar"]), batch["steer"])
            opt.zero_grad()
            loss.backward()
            opt.step()
            steps += 1
            if time.perf_counter() - t0 > seconds:
                break
        epoch += 1
    net.eval()
    preds, ys = [], []
    with torch.no_grad():
        for batch in dm.test_dataloader():
            preds.append(net(batch["cams"], batch["lidar"]))
            ys.append(batch["steer"])
    p, y = torch.cat(preds).numpy(), torch.cat(ys).numpy()
    turn = np.abs(y) > 0.33
    return {"test_mse": float(np.mean((p - y) ** 2)), "test_mse_turns": float(np.mean((p[turn] - y[turn]) ** 2)),
            "steps": steps, "samples": steps * dm.batch_size}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data")
    ap.add_argument("--nets", nargs="+", default=["lidar_only", "single_camera"])
    ap.add_argument("--seconds", type=float, default=150.0, help="training budget per network")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--samples-per-bin", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    warnings.filterwarnings("ignore", message=".*steering bin.*")
    dm = DriveDataModule(args.data, args.batch_size, args.samples_per_bin, args.seed, eval_batch_size=128)
    train_y = np.asarray(dm.dataset.split("train").steer)
    test_y = np.asarray(dm.dataset.split("test").steer)
    turn = np.abs(test_y) > 0.33
    mean = float(train_y.mean())
    results = {"mean_predictor": {"test_mse": float(np.mean((test_y - mean) ** 2)),
                                  "test_mse_turns": float(np.mean((test_y[turn] - mean) ** 2))}}
    print(json.dumps({"mean_predictor": results["mean_predictor"]}), flush=True)
    for net_id in args.nets:
        results[net_id] = fit(dm, net_id, args.seconds, args.lr, args.seed)
        print(json.dumps({net_id: results[net_id]}), flush=True)
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
