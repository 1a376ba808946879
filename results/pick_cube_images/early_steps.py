import glob, numpy as np, torch
torch.set_num_threads(2)
from learning.prior import BehaviourPrior
from learning.images import transition_images
from teleop.record.reader import load_transitions
b = load_transitions(glob.glob("/tmp/imgexp/demos_cam/*.mcap"), outcomes=("success",))
runs = {"blind": "/tmp/imgexp/bc_blind", "cam": "/tmp/imgexp/bc_cam", "cam_hide_dq": "/tmp/hideexp/bc_cam_hide_dq",
        "cam_hide_arm": "/tmp/hideexp/bc_cam_hide_arm", "cam_chunk40": "/tmp/hideexp/bc_cam_chunk40", "cam_hide_arm_keep_pos": "/tmp/hideexp/bc_cam_hide_arm_keep_pos"}
obs = torch.as_tensor(b.obs, dtype=torch.float32)
ti = None
steps = (0, 1, 2, 5)
idx = {k: np.flatnonzero(b.step == k) for k in steps}
H = 10  # where the expert is 10 steps later (0.5 s): its target then, minus the flange now
print("expert: spread over placements of the flange target 10 steps ahead, minus the flange now [mm]:",
      {k: round(1e3 * float(np.linalg.norm(np.std([b.action[i + H, :2] - b.obs[i, 14:16] for i in idx[k]], axis=0))), 2) for k in steps})
for name, run in runs.items():
    p = BehaviourPrior.load(run + "/prior.pt")
    img = None
    if p.cameras:
        ti = ti or transition_images(b, p.config.images)
        img = torch.from_numpy(ti.images)
    res = {}
    with torch.no_grad():
        for k in steps:
            i = idx[k]
            ch = p.policy.actions(obs[i], None if img is None else img[i]).numpy()  # (n, Hp, 22)
            h = min(H, ch.shape[1] - 1)
            pred = ch[:, h, :2] - b.obs[i, 14:16]
            want = np.stack([b.action[j + h, :2] for j in i]) - b.obs[i, 14:16]
            res[k] = round(1e3 * float(np.linalg.norm(pred - want, axis=1).mean()), 2)
    print(name, "error of the chunk's step-10 xy [mm] at demo steps", res)
