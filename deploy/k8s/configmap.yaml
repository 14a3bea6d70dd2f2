# The run config, mounted at /etc/marl in the learner and worker pods.
#
# The entry is a copy of configs/simple_speaker_listener.toml (tests/test_deploy.py checks that
# it still matches). The router's config, the logins and the run secret are not here: they are
# the Secret marl-secrets (see router.yaml). Regenerate after changing the config:
#   kubectl create configmap marl-config \
#     --from-file=configs/simple_speaker_listener.toml \
#     --dry-run=client -o yaml > deploy/k8s/configmap.yaml
# or edit in place and roll the pods:
#   kubectl apply -f deploy/k8s/configmap.yaml
#   kubectl rollout restart deployment -l app.kubernetes.io/name=marl
apiVersion: v1
kind: ConfigMap
metadata:
  name: marl-config
  labels:
    app.kubernetes.io/name: marl
data:
  simple_speaker_listener.toml: |
    # MADDPG on speaker-listener: the speaker sees the goal colour, the listener must be told.
    # Paper defaults (Lowe et al. 2017) except where measured better (docs/results.md): sigmoid
    # action head (the paper's softmax caps the return near -16.7), lr 1e-3 instead of 1e-2
    # (1e-2 peaks early, then decays) decaying to 1e-4 over 15k updates, 256 hidden units and
    # 40 samples per inserted transition (the paper's 1024-batch update every 100 steps is ~10):
    # the listener stops on its goal instead of short of it.
    seed = 0

    [env]
    name = "simple_speaker_listener_v4"
    max_cycles = 25

    [algo]
    name = "maddpg"
    hidden = 256
    actor_lr = 1e-3
    critic_lr = 1e-3
    gamma = 0.95
    tau = 0.01
    batch_size = 1024
    grad_clip = 0.5
    logit_reg = 1e-3
    temperature = 1.0
    box_head = "sigmoid"
    lr_final_fraction = 0.1
    lr_decay_updates = 15000

    [replay]
    capacity = 1000000

    [learner]
    samples_per_insert = 40.0
    learning_starts = 25600
    insert_slack = 20000
    publish_every = 10
    max_seconds = 1800.0
    checkpoint_every_s = 300.0

    [worker]
    envs = 8
    batch_transitions = 200

    [eval]
    episodes = 100
    seed = 1000000
    every_s = 30.0
