# BenchMARL task: `baseline` in the shipped ceda's choice space (ceda/marl/benchmarl_task.py)
scenario: baseline
action_space: choice  # or primitive: the paper's five moves
reward: ceda  # the reward `ceda train-set` learns from; "paper": SPEC §4 as written
decide_every: 10  # world steps a choice is held at most (ceda's own)
mask_actions: true  # primitive only: the paper's legality mask
