# MLflow tracking server for groove on Kubernetes: PostgreSQL (a StatefulSet) for runs
# and metrics, a PersistentVolumeClaim for artifacts (proxied by the server, so clients
# need only the tracking URI), and the Service `mlflow` on port 5000 that
# deploy/kuberay/rayjob.yaml's `--tracking-uri http://mlflow:5000` names. Apply it to
# the namespace the Ray pods run in, after creating the Secrets (README.md):
#
#   kubectl create secret generic mlflow-db --from-literal=password="$(openssl rand -hex 16)"
#   kubectl create secret generic mlflow-auth --from-literal=admin-password="$(openssl rand -hex 16)" \
#       --from-literal=flask-secret-key="$(openssl rand -hex 32)"
#   kubectl apply -f deploy/mlflow/mlflow-k8s.yaml
#
# The server signs users in (MLflow's basic-auth app; users in a volume of their own) and
# is reached inside the cluster only: a ClusterIP Service, no Ingress.
apiVersion: v1
kind: Service
metadata:
  name: mlflow-postgres
  labels: {app.kubernetes.io/name: mlflow-postgres}
spec:
  selector: {app.kubernetes.io/name: mlflow-postgres}
  ports:
    - {name: postgres, port: 5432, targetPort: 5432}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: mlflow-postgres
  labels: {app.kubernetes.io/name: mlflow-postgres}
spec:
  serviceName: mlflow-postgres
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: mlflow-postgres}
  template:
    metadata:
      labels: {app.kubernetes.io/name: mlflow-postgres}
    spec:
      containers:
        - name: postgres
          image: postgres:17
          env:
            - {name: POSTGRES_USER, value: mlflow}
            - {name: POSTGRES_DB, value: mlflow}
            - name: POSTGRES_PASSWORD
              valueFrom:
                secretKeyRef: {name: mlflow-db, key: password}
            # A subdirectory: the volume's root holds lost+found, which initdb refuses.
            - {name: PGDATA, value: /var/lib/postgresql/data/pgdata}
          ports:
            - {containerPort: 5432, name: postgres}
          readinessProbe:
            exec:
              command: ["pg_isready", "-U", "mlflow", "-d", "mlflow"]
            periodSeconds: 5
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 2Gi}
          volumeMounts:
            - {name: data, mountPath: /var/lib/postgresql/data}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 20Gi}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: mlflow-artifacts
  labels: {app.kubernetes.io/name: mlflow}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 200Gi}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: mlflow-auth
  labels: {app.kubernetes.io/name: mlflow}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 1Gi}
---
# deploy/mlflow/basic_auth.ini, word for word (a test keeps the two equal).
apiVersion: v1
kind: ConfigMap
metadata:
  name: mlflow-auth-config
  labels: {app.kubernetes.io/name: mlflow}
data:
  basic_auth.ini: |
    # MLflow's basic-auth app (`mlflow server --app-name basic-auth`, the mlflow[auth] extra)
    # for deploy/mlflow/: read through MLFLOW_AUTH_CONFIG_PATH. mlflow-k8s.yaml carries the
    # same text in its ConfigMap (a test keeps the two equal). No secret lives here: the
    # admin password comes from MLFLOW_AUTH_ADMIN_PASSWORD (.env, or the Kubernetes Secret
    # mlflow-auth) and is used once, to create the admin on the first start.
    [mlflow]
    # Signed-in users read every experiment, and manage those they create.
    default_permission = READ
    # Users and permissions, on a volume of their own: not in the artifact store, which the
    # server lists and serves.
    database_uri = sqlite:////home/mlflow/auth/basic_auth.db
    admin_username = admin
    authorization_function = mlflow.server.auth:authenticate_request_basic_auth
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mlflow
  labels: {app.kubernetes.io/name: mlflow}
spec:
  # One replica: the artifact volume is ReadWriteOnce. For more, put artifacts in S3
  # (--artifacts-destination s3://...) and raise this.
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: mlflow}
  template:
    metadata:
      labels: {app.kubernetes.io/name: mlflow}
    spec:
      securityContext: {fsGroup: 1000}
      # The server migrates the database schema on start, so it waits for PostgreSQL.
      initContainers:
        - name: wait-for-postgres
          image: postgres:17
          command: ["sh", "-c", "until pg_isready -h mlflow-postgres -p 5432 -U mlflow; do sleep 2; done"]
      containers:
        - name: mlflow
          image: groove-mlflow:0.1.0
          imagePullPolicy: IfNotPresent
          env:
            - {name: MLFLOW_DISABLE_TELEMETRY, value: "true"}
            # The server's job runner starts extra processes groove never uses.
            - {name: MLFLOW_SERVER_ENABLE_JOB_EXECUTION, value: "false"}
            - name: POSTGRES_PASSWORD
              valueFrom:
                secretKeyRef: {name: mlflow-db, key: password}
            # Sign-in (--app-name basic-auth): the ConfigMap's settings, the admin's first
            # password and the CSRF key from the Secret mlflow-auth.
            - {name: MLFLOW_AUTH_CONFIG_PATH, value: /etc/mlflow/basic_auth.ini}
            - name: MLFLOW_AUTH_ADMIN_PASSWORD
              valueFrom:
                secretKeyRef: {name: mlflow-auth, key: admin-password}
            - name: MLFLOW_FLASK_SERVER_SECRET_KEY
              valueFrom:
                secretKeyRef: {name: mlflow-auth, key: flask-secret-key}
          command: ["mlflow", "server"]
          args:
            - --backend-store-uri
            # $(POSTGRES_PASSWORD) is expanded by Kubernetes from the env above.
            - postgresql://mlflow:$(POSTGRES_PASSWORD)@mlflow-postgres:5432/mlflow
            - --serve-artifacts
            - --artifacts-destination
            - /mlartifacts
            - --host
            - 0.0.0.0
            - --port
            - "5000"
            - --workers
            - "4"
            - --app-name
            - basic-auth
            # Host headers the server accepts (it rejects others, against DNS
            # rebinding): the Service by short and full name, and localhost for
            # `kubectl port-forward`.
            - --allowed-hosts
            - mlflow,mlflow:5000,mlflow.*.svc,mlflow.*.svc:5000,mlflow.*.svc.cluster.local,mlflow.*.svc.cluster.local:5000,localhost,localhost:*,127.0.0.1,127.0.0.1:*
          ports:
            - {containerPort: 5000, name: http}
          readinessProbe:
            httpGet: {path: /health, port: http}
            periodSeconds: 10
          livenessProbe:
            httpGet: {path: /health, port: http}
            initialDelaySeconds: 30
            periodSeconds: 20
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: artifacts, mountPath: /mlartifacts}
            - {name: auth, mountPath: /home/mlflow/auth}
            - {name: auth-config, mountPath: /etc/mlflow, readOnly: true}
      volumes:
        - name: artifacts
          persistentVolumeClaim: {claimName: mlflow-artifacts}
        - name: auth
          persistentVolumeClaim: {claimName: mlflow-auth}
        - name: auth-config
          configMap: {name: mlflow-auth-config}
---
apiVersion: v1
kind: Service
metadata:
  name: mlflow
  labels: {app.kubernetes.io/name: mlflow}
spec:
  type: ClusterIP  # inside the cluster only; from outside, `kubectl port-forward`
  selector: {app.kubernetes.io/name: mlflow}
  ports:
    - {name: http, port: 5000, targetPort: http}
