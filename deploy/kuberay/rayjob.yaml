# One meta-training run as a RayJob (KubeRay >= 1.6, see README.md): KubeRay brings up a
# cluster with the spec below (the same as raycluster.yaml; a test keeps them equal),
# submits the entrypoint from a submitter pod once the cluster is ready, and deletes the
# cluster when the job ends. Apply deploy/mlflow/mlflow-k8s.yaml to the same namespace
# first: the tracking URI is its Service.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: groove-train
  labels:
    app.kubernetes.io/name: groove
spec:
  # Runs on the head, as the job's driver: the coordinator. The code is the image's; with
  # 1 worker of 8 GPUs there is room for 8 Learners.
  entrypoint: groove train --preset paper --address auto --num-learners 8 --tracking-uri http://mlflow:5000
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  rayClusterSpec:
    rayVersion: "2.60.0"
    # Ray token authentication. KubeRay sets RAY_AUTH_MODE=token and RAY_AUTH_TOKEN (from
    # this Secret, key `auth_token`) on every Ray container and on the RayJob submitter.
    # The Secret is made by hand (README) so that clients outside the cluster know the token.
    authOptions:
      mode: token
      secretName: groove-ray-auth
    headGroupSpec:
      # The head's Service (dashboard and job API, GCS, client) stays inside the cluster;
      # from outside, `kubectl port-forward`. Every port asks for the Ray token.
      serviceType: ClusterIP
      rayStartParams:
        num-cpus: "16"
        num-gpus: "0"
      template:
        spec:
          containers:
            - name: ray-head
              image: groove:0.1.0-cuda
              imagePullPolicy: IfNotPresent
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
              env:
                # The same two variables KubeRay injects for authOptions, stated here so
                # the manifest says what the pods get.
                - name: RAY_AUTH_MODE
                  value: token
                - name: RAY_AUTH_TOKEN
                  valueFrom:
                    secretKeyRef: {name: groove-ray-auth, key: auth_token}
                # Ray 2.60 leaves CUDA_VISIBLE_DEVICES alone for actors that ask for no
                # GPU; this hides the GPUs from them (a Scorer must not grab GPU memory).
                - name: RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO
                  value: "1"
                - name: JAX_PLATFORMS
                  value: cpu
                # The job's driver runs here and signs in to MLflow (deploy/mlflow/'s
                # basic-auth server) as its admin, from that server's Secret.
                - name: MLFLOW_TRACKING_USERNAME
                  value: admin
                - name: MLFLOW_TRACKING_PASSWORD
                  valueFrom:
                    secretKeyRef: {name: mlflow-auth, key: admin-password}
              resources:
                requests: {cpu: "16", memory: 64Gi}
                limits: {cpu: "16", memory: 64Gi}
              volumeMounts:
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            # Ray's object store lives in /dev/shm; a pod's default is 64 MiB.
            - name: dshm
              emptyDir: {medium: Memory, sizeLimit: 24Gi}
    workerGroupSpecs:
      - groupName: gpu-workers
        # One Learner per GPU: `groove train --num-learners` at most 8 x replicas.
        replicas: 1
        minReplicas: 1
        maxReplicas: 4
        rayStartParams:
          num-cpus: "96"
          num-gpus: "8"
        template:
          spec:
            tolerations:
              - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
            containers:
              - name: ray-worker
                image: groove:0.1.0-cuda
                imagePullPolicy: IfNotPresent
                env:
                  - name: RAY_AUTH_MODE
                    value: token
                  - name: RAY_AUTH_TOKEN
                    valueFrom:
                      secretKeyRef: {name: groove-ray-auth, key: auth_token}
                  - name: RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO
                    value: "1"
                # An 8 x H100 node (typically 192-224 cores, 2 TiB) less room for the
                # kubelet and system daemons.
                resources:
                  requests: {cpu: "96", memory: 960Gi, nvidia.com/gpu: 8}
                  limits: {cpu: "96", memory: 960Gi, nvidia.com/gpu: 8}
                volumeMounts:
                  - {name: dshm, mountPath: /dev/shm}
            volumes:
              - name: dshm
                emptyDir: {medium: Memory, sizeLimit: 200Gi}
