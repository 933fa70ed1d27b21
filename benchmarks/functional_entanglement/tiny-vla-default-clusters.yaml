# Functional entanglement of the token-space baseline (Häon et al.) on the tiny VLA
# (benchmarks/functional_entanglement/build.sh with CLUSTERS=1 copies this beside the clusters it
# derives). Each concept's cluster is the 20 FFN neurons, over every layer, whose value vectors'
# top tokens lie nearest its words (`vla-steer clusters --method knn --size 20`): faster (fast,
# quickly, rapidly, swiftly), higher (high, up, lift, raise), open (open, opened, ajar, pull), on (on,
# lit, burning, hot), front (front, ahead, forward, before). Each is set to 2, 6 and 12 at every
# position and pass (the paper's override) on the residual run's three tasks, seeds and length; every
# episode records every concept's read-out. The null: a random set of each cluster's per-layer
# counts at 12. Geometry: |cos| between the clusters' value-vector sums (what their neurons write).
# The family of tests is declared in steering/experiment/functional.py.
name: functional_entanglement_clusters
model: tiny-vla-default
tasks: [close_drawer, stove_off, bowl_behind_plate]
episodes: 30
seed: 50000
max_steps: 300
gifs: 0
conditions:
  - {name: unsteered, type: unsteered}
  - {name: "cluster:faster", type: neurons, clusters: clusters/faster.yaml, alpha: [2, 6, 12]}
  - {name: "cluster:higher", type: neurons, clusters: clusters/higher.yaml, alpha: [2, 6, 12]}
  - {name: "cluster:open", type: neurons, clusters: clusters/open.yaml, alpha: [2, 6, 12]}
  - {name: "cluster:on", type: neurons, clusters: clusters/on.yaml, alpha: [2, 6, 12]}
  - {name: "cluster:front", type: neurons, clusters: clusters/front.yaml, alpha: [2, 6, 12]}
  - {name: "cluster:faster_random", type: random_neurons, clusters: clusters/faster.yaml, alpha: 12, seed: 1}
  - {name: "cluster:higher_random", type: random_neurons, clusters: clusters/higher.yaml, alpha: 12, seed: 1}
  - {name: "cluster:open_random", type: random_neurons, clusters: clusters/open.yaml, alpha: 12, seed: 1}
  - {name: "cluster:on_random", type: random_neurons, clusters: clusters/on.yaml, alpha: 12, seed: 1}
  - {name: "cluster:front_random", type: random_neurons, clusters: clusters/front.yaml, alpha: 12, seed: 1}
