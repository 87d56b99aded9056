"""Run by the outside reader's own Python (.venv/lerobot-reader: the lerobot-dataset package, LeRobot's
LeRobotDataset): load a dataset hil exported and print what LeRobot sees, as JSON.

    python lerobot_reader.py ROOT [CHUNK]   CHUNK: also query action chunks of that many steps
"""

import json
import sys
import warnings

warnings.filterwarnings("ignore")

import torch  # noqa: E402
from ledataset.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

root, chunk = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 0
fps = json.load(open(f"{root}/meta/info.json"))["fps"]
delta = {"action": [i / fps for i in range(chunk)]} if chunk else None
ds = LeRobotDataset("hil/export-check", root=root, delta_timestamps=delta)
loader = torch.utils.data.DataLoader(ds, batch_size=16, shuffle=False)
batches = sum(1 for _ in loader)  # a training loop's pass over every frame
frames = []
for i in range(len(ds)):
    item = ds[i]
    row = {k: (v.tolist() if isinstance(v, torch.Tensor) else v) for k, v in item.items()
           if not k.startswith("observation.images.")}
    row["images"] = {k[len("observation.images."):]: {"shape": list(v.shape), "mean": float(v.float().mean()),
                                                       "first_pixel": v[:, 0, 0].tolist()}
                     for k, v in item.items() if k.startswith("observation.images.")}
    frames.append(row)
print(json.dumps({"episodes": ds.meta.total_episodes, "frames": len(ds), "fps": ds.fps, "batches": batches,
                  "camera_keys": ds.meta.camera_keys, "features": sorted(ds.features), "items": frames}))
