# Ray cluster launcher config for on-premise eight-GPU servers (`ray up`).
# See deploy/ray/README.md: prerequisites, the token, and how to submit `groove train`.
#
#   ray get-auth-token --generate          # once, on the machine you run `ray up` from
#   ray up deploy/ray/cluster-onprem.yaml  # after filling in the IPs and the SSH user
#
# Layout: the head runs the coordinator (the job's driver), the LevelBuffer actor and
# some Scorers on CPUs, and offers no GPU to Ray; each worker is one 8-GPU server
# that offers its 8 GPUs, one Learner actor each.
cluster_name: groove

provider:
  type: local
  head_ip: HEAD_IP          # placeholder: the head server's address
  worker_ips:               # placeholders: one entry per 8-GPU server
    - WORKER_1_IP
    - WORKER_2_IP

auth:
  ssh_user: ubuntu                       # placeholder: a user with docker rights on every node
  ssh_private_key: ~/.ssh/id_ed25519     # placeholder: that user's key

# Every node runs the same image: Ray refuses a node whose Python differs from the
# head's down to the patch release, and the CPU image's Python is not the CUDA image's.
docker:
  image: groove:0.1.0-cuda
  container_name: groove_ray
  # The image is loaded on every node beforehand (see README). With a registry, use its
  # full name above and set this to true.
  pull_before_run: false
  run_options:
    - --ulimit=nofile=65536:65536
    # Token authentication, on for every process in the container: `ray start` refuses
    # to start without the token file below instead of coming up open.
    - --env=RAY_AUTH_MODE=token
    # Ray 2.60 leaves CUDA_VISIBLE_DEVICES alone for actors that ask for no GPU, so a
    # Scorer or the LevelBuffer on a GPU server would see all eight GPUs and JAX would
    # take 75% of each one's memory. This makes Ray hide the GPUs from such actors.
    - --env=RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO=1
  head_run_options:
    # The head has no GPU work; JAX on CPU without probing for CUDA.
    - --env=JAX_PLATFORMS=cpu
  worker_run_options:
    - --gpus=all

# The cluster's token, generated once with `ray get-auth-token --generate` on the
# machine running `ray up`, copied to ~/.ray/auth_token (Ray's default token path) in
# every node's container. The head's autoscaler copies it on to workers it (re)starts.
# The MLflow sign-in of the job's driver (deploy/mlflow/'s server runs MLflow's basic-auth
# app), in the file MLflow clients read (~/.mlflow/credentials; README), copied the same way.
file_mounts:
  "~/.ray/auth_token": "~/.ray/auth_token"
  "~/.mlflow/credentials": "~/.mlflow/credentials"

# Run in the container on every node before Ray starts: fail fast, with a message, on a
# node that is not what this file assumes.
setup_commands:
  - test -s ~/.ray/auth_token || { echo "no Ray token at ~/.ray/auth_token (see deploy/ray/README.md)"; exit 1; }
  - python -c "import groove_core, services"

head_setup_commands:
  - test -s ~/.mlflow/credentials || { echo "no MLflow sign-in at ~/.mlflow/credentials (see deploy/ray/README.md)"; exit 1; }

worker_setup_commands:
  - >-
    n=$(python -c "import jax; print(jax.device_count() if jax.default_backend() == 'gpu' else 0)");
    [ "$n" = 8 ] || { echo "expected 8 GPUs on this worker, JAX sees $n"; exit 1; }

# The dashboard (and the job API, the same server) listens on the head's loopback only:
# reach it through SSH, `ray dashboard deploy/ray/cluster-onprem.yaml` (README). It asks
# for the Ray token too.
head_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536;
    ray start --head --port=6379 --num-gpus=0 --dashboard-host=127.0.0.1
    --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536;
    ray start --address=$RAY_HEAD_IP:6379 --num-gpus=8
