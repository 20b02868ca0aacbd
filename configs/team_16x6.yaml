# A team of 16 followers and 6 leaders on a random strongly connected follower graph (mean
# in-degree 2) with sparse pinning; starts uniform in a 20 m cube (seed 0). The paper's vehicle,
# leader dynamics, disturbances, weights and learner. README "Other teams".
scenario:
  preset: random
  n_followers: 16
  n_leaders: 6
  graph: random
  mean_degree: 2.0
  pinning: sparse
  seed: 0
# The paper's channels [e; e_dot] (as configs/paper_faithful.yaml): the README's figures for
# this preset were measured with them. Without the integral_weight, n_intervals and episodes
# lines below it learns the default design's integral action (D38).
learner:
  position:
    integral_weight: null
    n_intervals: 80
    episodes: 1
  attitude:
    integral_weight: null
    n_intervals: 96
log:
  name: team_16x6
