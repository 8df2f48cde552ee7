"""Human dynamics from the captured poses (Yu, Park and Lee, SIGGRAPH Asia 2021): contact
estimation, a MuJoCo character fitted to each person, tracking policies trained with PPO over short
windows, and `maopose refine`, which writes the physically plausible motion beside the raw one."""
