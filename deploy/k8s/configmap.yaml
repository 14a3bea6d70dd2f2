# The run config and the router config, mounted at /etc/marl in every marl pod.
#
# The two entries are copies of configs/simple_speaker_listener.toml and
# deploy/zenoh/router.json5 (tests/test_deploy.py checks that they still match).
# Regenerate after changing either file:
#   kubectl create configmap marl-config \
#     --from-file=configs/simple_speaker_listener.toml --from-file=deploy/zenoh/router.json5 \
#     --dry-run=client -o yaml > deploy/k8s/configmap.yaml
# or edit in place and roll the pods:
#   kubectl apply -f deploy/k8s/configmap.yaml
#   kubectl rollout restart deployment/marl-router deployment/marl-learner deployment/marl-worker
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
  router.json5: |
    // Plain Zenoh router config for the marl system (no authentication, TCP only).
    //
    // Used by:   marl router --config deploy/zenoh/router.json5 [--listen tcp/0.0.0.0:7447]
    // Also a valid zenohd config:   zenohd -c deploy/zenoh/router.json5
    // `--listen` on the marl command line replaces listen/endpoints below.
    {
      mode: "router",

      listen: {
        endpoints: ["tcp/0.0.0.0:7447"],
      },

      // No multicast discovery: every process is told where the router is (--connect).
      // Gossip stays on: it only exchanges locators over links that already exist.
      scouting: {
        multicast: { enabled: false },
        gossip: { enabled: true },
      },

      // The admin space lets `marl monitor` (or any client) list sessions, links,
      // subscribers and liveliness tokens with get("@/**").
      adminspace: {
        enabled: true,
        permissions: { read: true, write: false },
      },

      transport: {
        // Same-host shared memory off: zenoh drops a message on that path silently when a process
        // is descheduled ~100 ms at the wrong moment or cannot map a segment (eclipse-zenoh/zenoh
        // issues 2628, 2788); here a lost transition batch would show up as a gap. TCP loopback
        // carries the ~10 messages/s of ~50 KB a run needs many times over.
        shared_memory: { enabled: false },
        link: {
          tx: {
            queue: {
              congestion_control: {
                block: {
                  // Microseconds. A link whose peer does not drain a BLOCK message for this long
                  // is closed and its queued messages are lost. Zenoh's default is 5000000 (5 s),
                  // shorter than a learner's checkpoint or GC pause; 60 s here.
                  wait_before_close: 60000000,
                },
              },
            },
          },
        },
      },
    }
