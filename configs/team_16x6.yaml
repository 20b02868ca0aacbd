# A team of 16 followers and 6 leaders on a random strongly connected follower graph (mean
# in-degree 2) with sparse pinning; starts uniform in a 20 m cube (seed 0). The paper's vehicle,
# leader dynamics, disturbances, weights and learner. README "Other teams".
# The paper's channels [e; e_dot]: the README's figures for this preset were measured with
# them. Without this line it learns the default design's integral action (D38).
base: paper_faithful.yaml
scenario:
  preset: random
  n_followers: 16
  n_leaders: 6
  graph: random
  mean_degree: 2.0
  pinning: sparse
  seed: 0
log:
  name: team_16x6
