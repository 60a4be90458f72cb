# Evaluation of the behaviours (obstacles, search) on unseen arena layouts (meped_rl.envs.seeds.EVALUATION_SEEDS).
# Every knob with its default; override on the command line, e.g.
#   .venv/bin/python recipes/evaluate_behaviours.py run=demo episodes=6 behaviours=[obstacles]

run: default               # outputs go to outputs/<run>/behaviours/
seed_offset: 0             # layout i uses seed EVALUATION_SEEDS.start + seed_offset + i
threads: 2                 # physics threads of the batched env
variant: simplified
behaviours: [obstacles, search]   # obstacles: Braitenberg avoidance | search: random-walk search with a colour detector
arena_family: open         # the search layouts (meped_rl.envs.arena): open | occluded (a wall hides the ball in
                           # most layouts, distractors of other colours and shapes)
episodes: 50               # layouts per behaviour, one robot each, all in one batched env
seconds: 60.0              # time limit of an episode
plot_episodes: 6           # episodes drawn in the top-down path plot
strip_every: 4.0           # s between the frames of the camera strip (search, robot 0); 0: none
video: true                # search entries: robot 0's camera at every decision (5 Hz) as <entry>_camera.mp4
baselines: true            # the scripted baselines on the gait controller (false: only the learned entries)
learned_obstacles: null    # a recipes/train_behaviour.py checkpoint (behaviour_best.pt): also run it on the obstacles layouts
learned_search: null       # a recipes/train_search.py checkpoint (search_best.pt): run it (and, with learned_obstacles,
                           # the combined controller with it as the search layer) on the search layouts
random_walk_combined: true # with learned_obstacles: the combined controller over the random-walk search (search_combined)
search_prior: true         # with learned_search / learned_explorer: also run the search prior alone (the same
                           # detector, no learned MLP)
learned_explorer: null     # a recipes/train_search.py learner=explorer checkpoint (explorer.pt): run the search with
                           # learned exploration on the search layouts (search_explorer)
explorer_longest: true     # with learned_explorer: also its cycle walking the longest range (nothing learned)
locomotion: null           # DNN-CPG checkpoint walking the learned behaviour; null: the one it was trained over
