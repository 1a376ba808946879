import sys, json, torch
from collections import Counter
torch.set_num_threads(1)
from learning.online import RunPolicy
from tools.sim_session import SimSessionConfig, run_sim_session
run, seed, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
pol = RunPolicy(run)
cfg = SimSessionConfig(task="pick_cube", episodes=n, operator=False, seed=seed, method="bc", kind="evaluation",
                       cameras=pol.cameras, task_state=pol.obs_dim > 36)
rep = run_sim_session(cfg, pol)
print(json.dumps({"run": run, "seed": seed, "outcomes": Counter(e.outcome for e in rep.episodes),
                  "stages": Counter(e.stage for e in rep.episodes),
                  "stage_steps": [e.stage_steps for e in rep.episodes]}))
