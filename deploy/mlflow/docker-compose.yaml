# MLflow tracking server for groove: PostgreSQL for runs and metrics, MinIO (S3) for
# artifacts, proxied by the server so clients need only the tracking URI.
#
# The server signs users in (MLflow's basic-auth app) and listens on one address of this
# host, 127.0.0.1 unless MLFLOW_BIND_ADDRESS names an internal one.
#
#   cp deploy/mlflow/env.example deploy/mlflow/.env    # then set the passwords and the key
#   docker compose -f deploy/mlflow/docker-compose.yaml up -d --build
#   open http://localhost:5000                         # the UI: sign in as admin
#   groove train ... --tracking-uri http://THIS_HOST:5000   # with MLFLOW_TRACKING_USERNAME/PASSWORD
name: groove-mlflow

services:
  postgres:
    image: postgres:17
    environment:
      POSTGRES_USER: mlflow
      POSTGRES_DB: mlflow
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in deploy/mlflow/.env}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mlflow -d mlflow"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  minio:
    # MinIO's last community image release; any S3 endpoint works in its place
    # (change MLFLOW_S3_ENDPOINT_URL and the credentials below).
    image: quay.io/minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-mlflow}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in deploy/mlflow/.env}
    volumes:
      - minio-data:/data
    ports:
      - "127.0.0.1:9001:9001"   # the MinIO console, this host only
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  # Creates the artifact bucket once, then exits.
  create-bucket:
    image: groove-mlflow:0.1.0
    build:
      context: ../..
      dockerfile: docker/Dockerfile.mlflow
    depends_on:
      minio:
        condition: service_healthy
    environment:
      ARTIFACT_BUCKET: mlflow
      MLFLOW_S3_ENDPOINT_URL: http://minio:9000
      AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-mlflow}
      AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in deploy/mlflow/.env}
    command:
      - python
      - -c
      - |
        import os
        import boto3
        from botocore.exceptions import ClientError

        bucket = os.environ["ARTIFACT_BUCKET"]
        s3 = boto3.client("s3", endpoint_url=os.environ["MLFLOW_S3_ENDPOINT_URL"])
        try:
            s3.head_bucket(Bucket=bucket)
            print("bucket exists:", bucket)
        except ClientError:
            s3.create_bucket(Bucket=bucket)
            print("bucket created:", bucket)
    restart: "no"

  mlflow:
    image: groove-mlflow:0.1.0
    build:
      context: ../..
      dockerfile: docker/Dockerfile.mlflow
    depends_on:
      postgres:
        condition: service_healthy
      create-bucket:
        condition: service_completed_successfully
    environment:
      MLFLOW_DISABLE_TELEMETRY: "true"
      # The server's job runner starts extra processes groove never uses.
      MLFLOW_SERVER_ENABLE_JOB_EXECUTION: "false"
      # Unset: MLflow's default, localhost and private IPs (10.*, 172.16-31.*, 192.168.*).
      # Set it in .env to reach the server by a DNS name; it then replaces the default.
      MLFLOW_SERVER_ALLOWED_HOSTS: ${MLFLOW_ALLOWED_HOSTS:-}
      # Sign-in (--app-name basic-auth): users in a sqlite file on the mlflow-auth volume;
      # the admin's first password and the CSRF key from .env, never from a file here.
      MLFLOW_AUTH_CONFIG_PATH: /etc/mlflow/basic_auth.ini
      MLFLOW_AUTH_ADMIN_PASSWORD: ${MLFLOW_ADMIN_PASSWORD:?set MLFLOW_ADMIN_PASSWORD in deploy/mlflow/.env}
      MLFLOW_FLASK_SERVER_SECRET_KEY: ${MLFLOW_FLASK_SECRET_KEY:?set MLFLOW_FLASK_SECRET_KEY in deploy/mlflow/.env}
      MLFLOW_S3_ENDPOINT_URL: http://minio:9000
      AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-mlflow}
      AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in deploy/mlflow/.env}
    command:
      - mlflow
      - server
      - --backend-store-uri
      - postgresql://mlflow:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in deploy/mlflow/.env}@postgres:5432/mlflow
      # Artifacts go through the server (mlflow-artifacts:/ URIs) to this bucket, so
      # clients never need S3 credentials.
      - --serve-artifacts
      - --artifacts-destination
      - s3://mlflow/artifacts
      - --host
      - 0.0.0.0
      - --port
      - "5000"
      - --workers
      - "4"
      - --app-name
      - basic-auth
    volumes:
      - ./basic_auth.ini:/etc/mlflow/basic_auth.ini:ro
      - mlflow-auth:/home/mlflow/auth
    ports:
      # One address of this host, never all of them: 127.0.0.1 by default, or the internal
      # address a Ray cluster reaches it on (MLFLOW_BIND_ADDRESS in .env).
      - "${MLFLOW_BIND_ADDRESS:-127.0.0.1}:5000:5000"
    healthcheck:
      # /health is exempt from MLflow's Host-header check and from sign-in; the image has no curl.
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5000/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 20s
    restart: unless-stopped

volumes:
  postgres-data:
  minio-data:
  mlflow-auth:
