"""deploy/ and docker/ parse, and agree with each other and with pyproject.toml's pins.

Pure parsing: no Docker, Kubernetes or Ray cluster. Every check reads the real files and
compares real values, and where a tool has its own parser or validator (Ray's launcher
schema, `ray start`'s options, MLflow's Host check, the `groove` CLI) the check uses it.
"""

from __future__ import annotations

import ast
import importlib.util
import re
import shlex
import tomllib
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
DOCKER = ROOT / "docker"
ONPREM = DEPLOY / "ray" / "cluster-onprem.yaml"
RAYCLUSTER = DEPLOY / "kuberay" / "raycluster.yaml"
RAYJOB = DEPLOY / "kuberay" / "rayjob.yaml"
COMPOSE = DEPLOY / "mlflow" / "docker-compose.yaml"
MLFLOW_K8S = DEPLOY / "mlflow" / "mlflow-k8s.yaml"

GPUS_PER_NODE = 8
TRAIN_FLAGS = {"--preset", "--address", "--tracking-uri", "--num-learners"}
PRESETS = {"cpu", "paper", "smoke"}


# ----------------------------------------------------------------------------- helpers


def _load_script():
    spec = importlib.util.spec_from_file_location("pyproject_requirements", DOCKER / "pyproject_requirements.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


REQS = _load_script()


@pytest.fixture(scope="module")
def pyproject() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)


def _pin(pyproject: dict, name: str) -> str:
    """The exact `==` version pyproject.toml pins `name` to."""
    for dep in pyproject["project"]["dependencies"]:
        if REQS.requirement_name(dep) == name:
            match = re.search(r"==\s*([^\s,;]+)$", dep)
            assert match, f"{dep!r} is not an exact pin"
            return match.group(1)
    raise AssertionError(f"{name} is not in pyproject.toml's dependencies")


def _docs(path: Path) -> list[dict]:
    with open(path) as f:
        docs = [d for d in yaml.safe_load_all(f) if d is not None]
    assert docs, f"{path} has no YAML document"
    return docs


def _doc(path: Path) -> dict:
    docs = _docs(path)
    assert len(docs) == 1, f"{path}: expected one document, found {len(docs)}"
    return docs[0]


def _by_kind(docs: list[dict], kind: str, name: str) -> dict:
    found = [d for d in docs if d.get("kind") == kind and d["metadata"]["name"] == name]
    assert len(found) == 1, f"expected one {kind} {name!r}, found {len(found)}"
    return found[0]


def _walk(node):
    if isinstance(node, dict):
        yield node
        for value in node.values():
            yield from _walk(value)
    elif isinstance(node, list):
        for value in node:
            yield from _walk(value)


def _ray_pod_templates(cluster_spec: dict) -> list[dict]:
    return [cluster_spec["headGroupSpec"]["template"]] + [g["template"] for g in cluster_spec["workerGroupSpecs"]]


def _ray_containers(cluster_spec: dict) -> list[dict]:
    # KubeRay treats the first container of each pod as the Ray container.
    return [t["spec"]["containers"][0] for t in _ray_pod_templates(cluster_spec)]


def _env(container: dict) -> dict[str, dict]:
    return {e["name"]: e for e in container.get("env", [])}


def _docker_env(options: list[str]) -> dict[str, str]:
    """`--env=K=V`, `--env K=V`, `-e K=V` in docker run options -> {K: V}."""
    tokens = [t for opt in options for t in shlex.split(opt)]
    env, i = {}, 0
    while i < len(tokens):
        token = tokens[i]
        if token.startswith("--env="):
            key, _, value = token[len("--env=") :].partition("=")
            env[key] = value
        elif token in ("--env", "-e") and i + 1 < len(tokens):
            key, _, value = tokens[i + 1].partition("=")
            env[key] = value
            i += 1
        i += 1
    return env


@pytest.fixture(scope="module")
def ray_start():
    """Parse `ray start` arguments with Ray's own option parser (click), running nothing."""
    from ray.scripts.scripts import start

    def parse(args: list[str]) -> dict:
        return start.make_context("ray start", list(args)).params

    return parse


def _ray_start_args(command: str) -> list[str] | None:
    """The arguments of the `ray start` in a shell command line, or None."""
    for part in re.split(r";|&&|\|\|", command):
        tokens = shlex.split(part)
        if tokens[:2] == ["ray", "start"]:
            return tokens[2:]
    return None


def _train_options(command: str) -> dict[str, str]:
    """`groove train --flag value ...` -> {flag: value}; fails on anything else."""
    tokens = shlex.split(command, comments=True)
    assert tokens[:2] == ["groove", "train"], f"not a `groove train` command: {command!r}"
    options, rest = {}, tokens[2:]
    while rest:
        flag = rest.pop(0)
        if "=" in flag:
            flag, value = flag.split("=", 1)
        else:
            assert rest, f"{flag} has no value in {command!r}"
            value = rest.pop(0)
        assert flag in TRAIN_FLAGS, f"unknown `groove train` flag {flag} in {command!r}"
        assert flag not in options, f"{flag} given twice in {command!r}"
        options[flag] = value
    if "--preset" in options:
        assert options["--preset"] in PRESETS, command
    if "--num-learners" in options:
        assert int(options["--num-learners"]) >= 1, command
    if "--tracking-uri" in options:
        uri = urlsplit(options["--tracking-uri"])
        assert uri.scheme in ("http", "https") and uri.hostname, command
    return options


def _compose_interpolated(node):
    """Compose's `${VAR:-default}` -> default, `${VAR:?message}` and `${VAR}` -> `VAR`,
    as compose would with VAR set to its own name (defaults apply when VAR is unset)."""
    if isinstance(node, dict):
        return {k: _compose_interpolated(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_compose_interpolated(v) for v in node]
    if isinstance(node, str):
        return re.sub(
            r"\$\{(\w+)(?::-([^}]*)|:\?[^}]*)?\}",
            lambda m: m.group(2) if m.group(2) is not None else m.group(1),
            node,
        )
    return node


def _documented_images() -> dict[str, str]:
    """docker/README.md's table: image name -> Dockerfile path."""
    rows = re.findall(r"^\| `([^`]+)` \| `(docker/Dockerfile\.[\w]+)` \|", (DOCKER / "README.md").read_text(), re.M)
    assert rows, "docker/README.md has no image table"
    return dict(rows)


def _image_names(pyproject: dict) -> tuple[str, str, str]:
    version = pyproject["project"]["version"]
    return f"groove:{version}-cuda", f"groove:{version}-cpu", f"groove-mlflow:{version}"


def _deploy_images() -> list[tuple[Path, str]]:
    images = []
    for path in sorted(DEPLOY.rglob("*.yaml")):
        for doc in _docs(path):
            for node in _walk(doc):
                for key in ("image", "head_image", "worker_image"):
                    if isinstance(node.get(key), str):
                        images.append((path, node[key]))
    return images


def _dockerfile_runs(path: Path) -> list[str]:
    """The RUN instructions of a Dockerfile, continuation lines joined."""
    text = re.sub(r"\\\n", " ", path.read_text())
    return [line.strip()[4:] for line in text.splitlines() if line.strip().startswith("RUN ")]


def _pip_installs(run: str) -> list[list[str]]:
    commands = []
    for part in re.split(r"&&|;", run):
        tokens = shlex.split(part)
        if tokens[:2] == ["pip", "install"]:
            commands.append(tokens[2:])
    return commands


@pytest.fixture(scope="module")
def rayjob() -> dict:
    return _doc(RAYJOB)


@pytest.fixture(scope="module")
def raycluster() -> dict:
    return _doc(RAYCLUSTER)


@pytest.fixture(scope="module")
def mlflow_k8s() -> list[dict]:
    return _docs(MLFLOW_K8S)


def _gpu_group(cluster_spec: dict) -> dict:
    groups = [g for g in cluster_spec["workerGroupSpecs"] if g["groupName"] == "gpu-workers"]
    assert len(groups) == 1, "expected one worker group named gpu-workers"
    return groups[0]


def _mlflow_args(mlflow_k8s: list[dict]) -> list[str]:
    container = _by_kind(mlflow_k8s, "Deployment", "mlflow")["spec"]["template"]["spec"]["containers"][0]
    return container["command"] + container["args"]


def _flag(argv: list[str], flag: str) -> str:
    assert argv.count(flag) == 1, f"{flag} appears {argv.count(flag)} times in {argv}"
    return argv[argv.index(flag) + 1]


# ----------------------------------------------------------------------- every file parses


def test_every_yaml_file_parses():
    paths = sorted(DEPLOY.rglob("*.yaml"))
    assert {ONPREM, RAYCLUSTER, RAYJOB, COMPOSE, MLFLOW_K8S} <= set(paths)
    for path in paths:
        for doc in _docs(path):
            assert isinstance(doc, dict), path
    assert len(_docs(MLFLOW_K8S)) >= 2, "mlflow-k8s.yaml holds several objects"


# --------------------------------------------------------------------------------- docker


def test_documented_images_carry_the_project_version_and_build_commands_agree(pyproject):
    cuda, cpu, mlflow = _image_names(pyproject)
    documented = _documented_images()
    assert documented == {
        cuda: "docker/Dockerfile.cuda",
        cpu: "docker/Dockerfile.cpu",
        mlflow: "docker/Dockerfile.mlflow",
    }
    readme = (DOCKER / "README.md").read_text()
    for image, dockerfile in documented.items():
        assert (ROOT / dockerfile).is_file()
        build = rf"docker build -f {re.escape(dockerfile)} +-t {re.escape(image)} +\."
        assert re.search(build, readme), f"docker/README.md has no `docker build` line for {image}"
        # Each Dockerfile's header says how to build it; it must name the same tag.
        assert re.search(build, (ROOT / dockerfile).read_text()), f"{dockerfile}'s build comment is not {image}"


def test_every_image_in_deploy_is_documented_or_pinned(pyproject):
    documented = set(_documented_images())
    seen = set()
    for path, image in _deploy_images():
        if image.split("/")[-1].startswith("groove"):
            assert image in documented, f"{path.relative_to(ROOT)} uses {image}, not in docker/README.md"
            seen.add(image)
        else:
            # Third-party images: an explicit tag, never latest.
            tag = image.rsplit(":", 1)[-1] if ":" in image.split("/")[-1] else ""
            assert tag and tag != "latest", f"{path.relative_to(ROOT)}: {image} has no pinned tag"
    cuda, _, mlflow = _image_names(pyproject)
    assert {cuda, mlflow} <= seen


def test_ray_nodes_all_run_the_cuda_image(pyproject, raycluster, rayjob):
    # Ray refuses nodes whose Python patch release differs from the head's; the CPU and
    # CUDA images get Python from different places, so a cluster runs one image.
    cuda = _image_names(pyproject)[0]
    docker = _doc(ONPREM)["docker"]
    assert docker["image"] == cuda
    assert docker.get("head_image", cuda) == cuda and docker.get("worker_image", cuda) == cuda
    for spec in (raycluster["spec"], rayjob["spec"]["rayClusterSpec"]):
        assert {c["image"] for c in _ray_containers(spec)} == {cuda}


def test_dockerfiles_install_only_through_pyproject():
    expected_extra = {"Dockerfile.cpu": None, "Dockerfile.cuda": "cuda", "Dockerfile.mlflow": None}
    for name, extra in expected_extra.items():
        path = DOCKER / name
        text = path.read_text()
        assert re.search(r"^COPY pyproject\.toml docker/pyproject_requirements\.py ", text, re.M), name
        runs = _dockerfile_runs(path)
        generate = [r for r in runs if "pyproject_requirements.py" in r]
        assert len(generate) == 1, f"{name}: expected one RUN generating the requirements"
        gen_args = shlex.split(generate[0].split(">")[0])
        assert gen_args[:2] == ["python", "/tmp/groove-build/pyproject_requirements.py"], name
        assert gen_args[2] == "/tmp/groove-build/pyproject.toml", name
        assert "--jax-extra" not in gen_args, name
        if extra is None:
            assert "--extra" not in gen_args, name
        else:  # the image installs what `pip install '.[cuda]'` does
            assert gen_args[gen_args.index("--extra") + 1] == extra, name
        if name == "Dockerfile.mlflow":
            assert gen_args[gen_args.index("--only") + 1 :] == ["mlflow"]
        else:
            assert "--only" not in gen_args, name

        installs = [argv for run in runs for argv in _pip_installs(run)]
        assert installs, f"{name} installs nothing"
        for argv in installs:
            if argv[0] == "-r":
                assert argv[1] == "/tmp/groove-build/requirements.txt", name
                extras = argv[2:]
                # Only the MLflow server adds packages, and only exact pins.
                if name != "Dockerfile.mlflow":
                    assert extras == [], f"{name} installs {extras} beside pyproject's pins"
                for req in extras:
                    assert re.fullmatch(r"[A-Za-z0-9_.\-]+(\[[a-z0-9,]+\])?==[0-9][\w.]*", req), f"{name}: {req}"
            else:
                assert argv == ["--no-deps", "/tmp/groove-build/src"], f"{name}: pip install {argv}"
        assert any("pip check" in r for r in runs), f"{name} does not run pip check"
    for name in ("Dockerfile.cpu", "Dockerfile.cuda"):
        assert [a for run in _dockerfile_runs(DOCKER / name) for a in _pip_installs(run)] == [
            ["-r", "/tmp/groove-build/requirements.txt"],
            ["--no-deps", "/tmp/groove-build/src"],
        ], f"{name} must install the pins, then the project without re-resolving"


def test_cuda_requirements_differ_from_pyproject_only_in_the_jax_extra(pyproject):
    deps = pyproject["project"]["dependencies"]
    cpu = REQS.requirements(str(ROOT / "pyproject.toml"))
    cuda = REQS.requirements(str(ROOT / "pyproject.toml"), jax_extra="cuda12")
    assert cpu == deps
    assert len(cuda) == len(deps)
    changed = [i for i, (a, b) in enumerate(zip(deps, cuda)) if a != b]
    assert len(changed) == 1
    version = _pin(pyproject, "jax")
    assert deps[changed[0]] == f"jax[cpu]=={version}"
    assert cuda[changed[0]] == f"jax[cuda12]=={version}"
    # jax[cuda12]==V requires jaxlib==V exactly: another jaxlib pin would install on CPU
    # and fail to resolve only in the CUDA image.
    assert _pin(pyproject, "jaxlib") == version
    assert REQS.requirements(str(ROOT / "pyproject.toml"), only=["mlflow"]) == [f"mlflow=={_pin(pyproject, 'mlflow')}"]


def test_the_cuda_extra_is_the_pins_with_cuda_jax_and_nvml(pyproject):
    """`pip install '.[cuda]'` and the CUDA image: the same jax version with its CUDA 12
    build, plus nvidia-ml-py for MLflow's GPU system metrics; nothing else changes."""
    deps = pyproject["project"]["dependencies"]
    version = _pin(pyproject, "jax")
    assert f"jax[cuda12]=={version}" in pyproject["project"]["optional-dependencies"]["cuda"]
    got = REQS.requirements(str(ROOT / "pyproject.toml"), extra="cuda")
    assert got[: len(deps)] == REQS.requirements(str(ROOT / "pyproject.toml"), jax_extra="cuda12")
    assert [REQS.requirement_name(r) for r in got[len(deps):]] == ["nvidia-ml-py"]
    assert re.fullmatch(r"nvidia-ml-py==[0-9.]+", got[-1])


@pytest.mark.parametrize(
    "jax_line",
    ['"jax[cpu]>=0.10"', '"jax[cpu]"', '"jax==0.10.2"'],
    ids=["loose", "unpinned", "no-extra"],
)
def test_requirements_script_refuses_a_jax_it_cannot_swap_exactly(tmp_path, capsys, jax_line):
    pyproject = tmp_path / "pyproject.toml"
    pyproject.write_text(f'[project]\nname = "x"\ndependencies = [{jax_line}, "numpy==2.4.6"]\n')
    assert REQS.main([str(pyproject), "--jax-extra", "cuda12"]) == 1
    assert "jax" in capsys.readouterr().err
    # Without a swap the list is printed as it stands.
    assert REQS.main([str(pyproject)]) == 0
    assert capsys.readouterr().out.split() == [jax_line.strip('"').replace(" ", ""), "numpy==2.4.6"]


def test_requirements_script_refuses_a_name_that_is_not_pinned(capsys):
    assert REQS.main([str(ROOT / "pyproject.toml"), "--only", "mlflow", "no-such-package"]) == 1
    assert "no-such-package" in capsys.readouterr().err


def test_base_images_are_cuda_12_and_python_3_11(pyproject):
    from packaging.specifiers import SpecifierSet

    assert "3.11" in SpecifierSet(pyproject["project"]["requires-python"])
    froms = {name: re.findall(r"^FROM (\S+)", (DOCKER / name).read_text(), re.M) for name in
             ("Dockerfile.cuda", "Dockerfile.cpu", "Dockerfile.mlflow")}
    assert re.fullmatch(r"nvidia/cuda:12\.[\d.]+-base-ubuntu22\.04", froms["Dockerfile.cuda"][0])
    assert re.fullmatch(r"python:3\.11-slim(-\w+)?", froms["Dockerfile.cpu"][0])
    assert re.fullmatch(r"python:3\.11-slim(-\w+)?", froms["Dockerfile.mlflow"][0])
    assert all(len(f) == 1 for f in froms.values())
    cuda_runs = " ".join(_dockerfile_runs(DOCKER / "Dockerfile.cuda"))
    assert "python3.11 -m venv" in cuda_runs and "python3.11-venv" in cuda_runs


# ------------------------------------------------------------------------- ray on-premise


def test_onprem_config_passes_rays_launcher_validation():
    from ray.autoscaler._private.util import prepare_config, validate_config

    config = _doc(ONPREM)
    assert config["provider"]["type"] == "local"
    prepared = prepare_config(config)
    validate_config(prepared)  # what `ray up` runs before connecting anywhere
    assert prepared["max_workers"] == len(config["provider"]["worker_ips"]) >= 1


def test_onprem_workers_offer_eight_gpus_and_the_head_none(ray_start):
    config = _doc(ONPREM)
    heads = [a for a in map(_ray_start_args, config["head_start_ray_commands"]) if a is not None]
    workers = [a for a in map(_ray_start_args, config["worker_start_ray_commands"]) if a is not None]
    assert len(heads) == 1 and len(workers) == 1
    head, worker = ray_start(heads[0]), ray_start(workers[0])
    assert head["head"] and head["num_gpus"] == 0
    assert not worker["head"] and worker["num_gpus"] == GPUS_PER_NODE
    assert worker["address"] == f"$RAY_HEAD_IP:{head['port']}"
    assert "--num-gpus=8" in workers[0]
    # The worker check in the image agrees with what the worker offers Ray.
    assert any(f'[ "$n" = {GPUS_PER_NODE} ]' in c for c in config["worker_setup_commands"])


def test_onprem_keeps_token_auth_on_and_distributes_the_token():
    docker = _doc(ONPREM)["docker"]
    for role in ("head", "worker"):
        env = _docker_env(docker.get("run_options", []) + docker.get(f"{role}_run_options", []))
        assert env.get("RAY_AUTH_MODE") == "token", role
        assert env.get("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO") == "1", role
    assert "--gpus=all" in docker["worker_run_options"]
    config = _doc(ONPREM)
    # The token reaches Ray's default path in every container, and setup checks it did.
    assert config["file_mounts"].get("~/.ray/auth_token") == "~/.ray/auth_token"
    assert any("~/.ray/auth_token" in c for c in config["setup_commands"])


def test_no_deploy_file_turns_ray_auth_off():
    for path in sorted(DEPLOY.rglob("*")):
        # (Python's bytecode of deploy/ray/netns_cluster.py, written once a test has imported it, is no deploy file.)
        if path.is_file() and "__pycache__" not in path.parts:
            text = path.read_text()
            assert not re.search(r"RAY_AUTH_MODE\W+disabled", text), path
            assert not re.search(r"mode:\s*disabled", text), path


# -------------------------------------------------------------------------------- kuberay


def test_raycluster_gpu_group_requests_agree_with_its_ray_start_params(raycluster):
    assert raycluster["apiVersion"] == "ray.io/v1" and raycluster["kind"] == "RayCluster"
    group = _gpu_group(raycluster["spec"])
    params = group["rayStartParams"]
    # KubeRay takes rayStartParams as strings.
    assert all(isinstance(v, str) for v in params.values()), params
    resources = group["template"]["spec"]["containers"][0]["resources"]
    assert int(resources["limits"]["nvidia.com/gpu"]) == GPUS_PER_NODE
    assert int(resources["requests"].get("nvidia.com/gpu", GPUS_PER_NODE)) == GPUS_PER_NODE
    assert params["num-gpus"] == str(GPUS_PER_NODE)


def test_raycluster_cpus_and_head_gpus_agree_with_resources(raycluster):
    spec = raycluster["spec"]
    head = spec["headGroupSpec"]
    assert head["rayStartParams"]["num-gpus"] == "0"
    head_resources = head["template"]["spec"]["containers"][0]["resources"]
    assert "nvidia.com/gpu" not in head_resources.get("limits", {})
    for group in [head] + spec["workerGroupSpecs"]:
        resources = group["template"]["spec"]["containers"][0]["resources"]
        assert group["rayStartParams"]["num-cpus"] == str(resources["requests"]["cpu"])
        assert resources["limits"]["cpu"] == resources["requests"]["cpu"]
        assert resources["limits"]["memory"] == resources["requests"]["memory"]


def test_ray_start_params_are_real_ray_start_options(raycluster, ray_start):
    spec = raycluster["spec"]
    groups = [(spec["headGroupSpec"], ["--head"])] + [(g, []) for g in spec["workerGroupSpecs"]]
    for group, extra in groups:
        params = ray_start(extra + [f"--{k}={v}" for k, v in group["rayStartParams"].items()])
        assert params["num_gpus"] == int(group["rayStartParams"]["num-gpus"])


def test_every_ray_pod_mounts_shared_memory(raycluster):
    for template in _ray_pod_templates(raycluster["spec"]):
        volumes = {v["name"]: v for v in template["spec"]["volumes"]}
        mounts = {m["mountPath"]: m["name"] for m in template["spec"]["containers"][0]["volumeMounts"]}
        assert volumes[mounts["/dev/shm"]]["emptyDir"]["medium"] == "Memory"


def test_rayjob_runs_the_same_cluster_spec_as_the_raycluster(raycluster, rayjob):
    assert rayjob["apiVersion"] == "ray.io/v1" and rayjob["kind"] == "RayJob"
    assert rayjob["spec"]["rayClusterSpec"] == raycluster["spec"]
    assert rayjob["spec"]["shutdownAfterJobFinishes"] is True


def test_ray_version_is_the_pin(pyproject, raycluster):
    assert raycluster["spec"]["rayVersion"] == _pin(pyproject, "ray")


def test_every_ray_container_takes_its_token_from_the_auth_secret(raycluster):
    spec = raycluster["spec"]
    assert spec["authOptions"]["mode"] == "token"
    secret = spec["authOptions"]["secretName"]
    for container in _ray_containers(spec):
        env = _env(container)
        assert env["RAY_AUTH_MODE"]["value"] == "token", container["name"]
        assert env["RAY_AUTH_TOKEN"]["valueFrom"]["secretKeyRef"] == {"name": secret, "key": "auth_token"}
        assert env["RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO"]["value"] == "1", container["name"]
    # The README's command makes that Secret, with the key KubeRay reads.
    readme = (DEPLOY / "kuberay" / "README.md").read_text()
    assert re.search(rf"kubectl create secret generic {secret} \\\n\s+--from-literal=auth_token=", readme)


def test_rayjob_entrypoint_is_a_groove_train_on_the_cluster(rayjob):
    options = _train_options(rayjob["spec"]["entrypoint"])
    assert options["--address"] == "auto"
    assert options["--preset"] == "paper"
    group = _gpu_group(rayjob["spec"]["rayClusterSpec"])
    gpus = int(group["rayStartParams"]["num-gpus"]) * group["replicas"]
    # One Learner per GPU: more learners than GPUs would wait forever for a GPU.
    assert 1 <= int(options["--num-learners"]) <= gpus


def test_rayjob_entrypoint_parses_with_the_groove_cli(rayjob):
    from services.cli import build_parser

    parser = build_parser()
    argv = shlex.split(rayjob["spec"]["entrypoint"])[1:]
    args = vars(parser.parse_args(argv))
    for flag, value in _train_options(rayjob["spec"]["entrypoint"]).items():
        parsed = args[flag.lstrip("-").replace("-", "_")]
        assert str(parsed) == value, flag


def test_groove_train_lines_in_the_docs_use_real_flags():
    found = 0
    for path in sorted(DEPLOY.rglob("README.md")) + [DOCKER / "README.md"]:
        # A `groove train` up to the end of its line, a backtick or a line continuation.
        for match in re.finditer(r"groove train((?:[ \t]+[^\s`\\]+)*)", path.read_text()):
            tail = match.group(1).split()
            if tail == ["--help"]:
                continue
            options = _train_options("groove train " + " ".join(tail))
            assert options.get("--address", "auto") == "auto", path
            found += 1
    assert found >= 4


# --------------------------------------------------------------------------------- mlflow


def test_rayjob_tracking_uri_is_the_mlflow_service(rayjob, mlflow_k8s):
    uri = urlsplit(_train_options(rayjob["spec"]["entrypoint"])["--tracking-uri"])
    service = _by_kind(mlflow_k8s, "Service", uri.hostname)
    assert uri.hostname == "mlflow"
    ports = [p for p in service["spec"]["ports"] if p["port"] == uri.port]
    assert len(ports) == 1, f"Service {uri.hostname} has no port {uri.port}"
    deployment = _by_kind(mlflow_k8s, "Deployment", "mlflow")
    pod = deployment["spec"]["template"]
    assert service["spec"]["selector"].items() <= pod["metadata"]["labels"].items()
    assert deployment["spec"]["selector"]["matchLabels"].items() <= pod["metadata"]["labels"].items()
    container = pod["spec"]["containers"][0]
    target = ports[0]["targetPort"]
    container_port = next(p["containerPort"] for p in container["ports"] if target in (p["name"], p["containerPort"]))
    assert int(_flag(_mlflow_args(mlflow_k8s), "--port")) == container_port
    # Same namespace, or `mlflow` would not resolve from the Ray pods.
    namespaces = {d["metadata"].get("namespace") for d in mlflow_k8s + [rayjob]}
    assert len(namespaces) == 1


def test_mlflow_k8s_server_uses_postgres_and_served_artifacts(mlflow_k8s, pyproject):
    argv = _mlflow_args(mlflow_k8s)
    assert argv[:2] == ["mlflow", "server"]
    backend = urlsplit(_flag(argv, "--backend-store-uri"))
    assert backend.scheme == "postgresql"
    postgres = _by_kind(mlflow_k8s, "Service", backend.hostname)
    assert backend.port in {p["port"] for p in postgres["spec"]["ports"]}
    statefulset = _by_kind(mlflow_k8s, "StatefulSet", backend.hostname)
    assert postgres["spec"]["selector"].items() <= statefulset["spec"]["template"]["metadata"]["labels"].items()
    pg_env = _env(statefulset["spec"]["template"]["spec"]["containers"][0])
    assert backend.username == pg_env["POSTGRES_USER"]["value"]
    assert backend.path.lstrip("/") == pg_env["POSTGRES_DB"]["value"]
    # The password in the URI is Kubernetes' $(VAR) expansion of the Secret both share.
    assert backend.password == "$(POSTGRES_PASSWORD)"
    pod = _by_kind(mlflow_k8s, "Deployment", "mlflow")["spec"]["template"]["spec"]
    server_env = _env(pod["containers"][0])
    assert server_env["POSTGRES_PASSWORD"]["valueFrom"] == pg_env["POSTGRES_PASSWORD"]["valueFrom"]
    assert server_env["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"]["value"] == "false"
    assert server_env["MLFLOW_DISABLE_TELEMETRY"]["value"] == "true"
    assert int(_flag(argv, "--workers")) >= 1
    assert "--serve-artifacts" in argv
    destination = _flag(argv, "--artifacts-destination")
    mounts = {m["mountPath"]: m["name"] for m in pod["containers"][0]["volumeMounts"]}
    volumes = {v["name"]: v for v in pod["volumes"]}
    claim = volumes[mounts[destination]]["persistentVolumeClaim"]["claimName"]
    _by_kind(mlflow_k8s, "PersistentVolumeClaim", claim)
    assert pod["containers"][0]["image"] == _image_names(pyproject)[2]


def test_mlflow_allowed_hosts_admit_the_ray_pods_and_refuse_others(rayjob, mlflow_k8s):
    from mlflow.server.security_utils import is_allowed_host_header

    allowed = _flag(_mlflow_args(mlflow_k8s), "--allowed-hosts").split(",")
    netloc = urlsplit(_train_options(rayjob["spec"]["entrypoint"])["--tracking-uri"]).netloc
    for host in (netloc, "mlflow.groove.svc.cluster.local:5000", "localhost:5000"):
        assert is_allowed_host_header(allowed, host), host
    for host in ("evil.example.com", "mlflow.evil.example.com:5000", "203.0.113.7:5000"):
        assert not is_allowed_host_header(allowed, host), host


def test_compose_mlflow_server_uses_its_postgres_and_minio(pyproject):
    compose = _compose_interpolated(_doc(COMPOSE))
    services = compose["services"]
    assert {"postgres", "minio", "create-bucket", "mlflow"} <= set(services)
    mlflow = services["mlflow"]
    argv = mlflow["command"]
    assert argv[:2] == ["mlflow", "server"]
    backend = urlsplit(_flag(argv, "--backend-store-uri"))
    assert backend.scheme == "postgresql" and backend.hostname == "postgres" and backend.port == 5432
    pg_env = services["postgres"]["environment"]
    assert backend.username == pg_env["POSTGRES_USER"] and backend.path.lstrip("/") == pg_env["POSTGRES_DB"]
    assert "--serve-artifacts" in argv
    destination = urlsplit(_flag(argv, "--artifacts-destination"))
    bucket_env = services["create-bucket"]["environment"]
    assert destination.scheme == "s3" and destination.hostname == bucket_env["ARTIFACT_BUCKET"]
    for name in ("mlflow", "create-bucket"):
        endpoint = urlsplit(services[name]["environment"]["MLFLOW_S3_ENDPOINT_URL"])
        assert endpoint.hostname == "minio" and endpoint.port == 9000, name
        assert services[name]["environment"]["AWS_ACCESS_KEY_ID"] == services["minio"]["environment"]["MINIO_ROOT_USER"]
    assert int(_flag(argv, "--workers")) >= 1
    assert _flag(argv, "--port") == "5000" and [p.split(":", 1)[1] for p in mlflow["ports"]] == ["5000:5000"]
    assert mlflow["environment"]["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] == "false"
    assert mlflow["environment"]["MLFLOW_DISABLE_TELEMETRY"] == "true"
    # Health checks, and the server waits for them.
    for name in ("postgres", "minio", "mlflow"):
        assert services[name]["healthcheck"]["test"], name
    assert mlflow["depends_on"] == {
        "postgres": {"condition": "service_healthy"},
        "create-bucket": {"condition": "service_completed_successfully"},
    }
    assert services["create-bucket"]["depends_on"] == {"minio": {"condition": "service_healthy"}}
    image = _image_names(pyproject)[2]
    for name in ("mlflow", "create-bucket"):
        assert services[name]["image"] == image
        build = services[name]["build"]
        assert (COMPOSE.parent / build["context"] / build["dockerfile"]).resolve() == DOCKER / "Dockerfile.mlflow"
    script = services["create-bucket"]["command"]
    assert script[:2] == ["python", "-c"]
    ast.parse(script[2])  # the one-shot bucket script is valid Python
    assert "ARTIFACT_BUCKET" in script[2]


# ----------------------------------------------------------------------- security at the edges

AUTH_INI = DEPLOY / "mlflow" / "basic_auth.ini"


def _auth_config(monkeypatch, ini_text: str, tmp_path: Path):
    """MLflow's own reading of a basic-auth config file (no admin password from the env).
    Its module is loaded alone: the package around it needs Flask-WTF (the server image's
    mlflow[auth] extra), which clients do not install."""
    import mlflow.server

    spec = importlib.util.spec_from_file_location(
        "mlflow_auth_config", Path(mlflow.server.__file__).parent / "auth" / "config.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    read_auth_config = module.read_auth_config
    path = tmp_path / "basic_auth.ini"
    path.write_text(ini_text)
    monkeypatch.setenv("MLFLOW_AUTH_CONFIG_PATH", str(path))
    monkeypatch.delenv("MLFLOW_AUTH_ADMIN_PASSWORD", raising=False)
    monkeypatch.delenv("MLFLOW_AUTH_ADMIN_USERNAME", raising=False)
    return read_auth_config()


def _mounted_file(path: str, mounts: dict[str, str]) -> tuple[str, str]:
    """(volume name, path inside it) of ``path`` under one of ``mounts`` {mount path: volume}."""
    parent = [m for m in mounts if path.startswith(m.rstrip("/") + "/")]
    assert len(parent) == 1, f"{path} is on no mounted volume ({sorted(mounts)})"
    return mounts[parent[0]], path[len(parent[0].rstrip("/")) + 1:]


def test_mlflow_k8s_signs_users_in_with_secrets_from_a_secret(mlflow_k8s, monkeypatch, tmp_path):
    argv = _mlflow_args(mlflow_k8s)
    assert _flag(argv, "--app-name") == "basic-auth"
    pod = _by_kind(mlflow_k8s, "Deployment", "mlflow")["spec"]["template"]["spec"]
    container = pod["containers"][0]
    env = _env(container)
    # The admin's password and the CSRF key come from a Secret, never as values here.
    refs = {name: env[name]["valueFrom"]["secretKeyRef"] for name in
            ("MLFLOW_AUTH_ADMIN_PASSWORD", "MLFLOW_FLASK_SERVER_SECRET_KEY")}
    assert all("value" not in env[name] for name in refs)
    assert {r["name"] for r in refs.values()} == {"mlflow-auth"}
    # The README's command makes that Secret with both keys.
    readme = (DEPLOY / "mlflow" / "README.md").read_text()
    command = re.search(r"kubectl create secret generic mlflow-auth((?:\\\n|[^\n])*)", readme)
    assert command, "deploy/mlflow/README.md does not create the mlflow-auth Secret"
    for ref in refs.values():
        assert f"--from-literal={ref['key']}=" in command.group(1), ref
    # The config file is the ConfigMap's, the repository's basic_auth.ini word for word.
    mounts = {m["mountPath"]: m["name"] for m in container["volumeMounts"]}
    volumes = {v["name"]: v for v in pod["volumes"]}
    volume, key = _mounted_file(env["MLFLOW_AUTH_CONFIG_PATH"]["value"], mounts)
    configmap = _by_kind(mlflow_k8s, "ConfigMap", volumes[volume]["configMap"]["name"])
    assert configmap["data"][key] == AUTH_INI.read_text()
    config = _auth_config(monkeypatch, configmap["data"][key], tmp_path)
    assert config.admin_password is None  # no password in the file
    assert config.admin_username and config.default_permission in ("READ", "NO_PERMISSIONS")
    # Users live in a claim of their own: not the artifact store, which the server lists.
    db = urlsplit(config.database_uri)
    assert db.scheme == "sqlite"
    volume, _ = _mounted_file(db.path[1:] if db.path.startswith("//") else db.path, mounts)
    claim = volumes[volume]["persistentVolumeClaim"]["claimName"]
    _by_kind(mlflow_k8s, "PersistentVolumeClaim", claim)
    assert volume != mounts[_flag(argv, "--artifacts-destination")]


def test_compose_mlflow_signs_users_in_with_secrets_from_dot_env(monkeypatch, tmp_path):
    raw = _doc(COMPOSE)["services"]["mlflow"]
    mlflow = _compose_interpolated(raw)
    assert _flag(mlflow["command"], "--app-name") == "basic-auth"
    for name in ("MLFLOW_AUTH_ADMIN_PASSWORD", "MLFLOW_FLASK_SERVER_SECRET_KEY"):
        # Required from .env (`${VAR:?...}`): compose refuses to start without it.
        var = re.fullmatch(r"\$\{(\w+):\?[^}]+\}", raw["environment"][name])
        assert var, f"{name} is not a required .env variable"
        assert re.search(rf"^{var.group(1)}=$", (DEPLOY / "mlflow" / "env.example").read_text(), re.M), var.group(1)
    mounts = {}
    for spec in mlflow["volumes"]:
        source, target = spec.split(":")[:2]
        mounts[target] = source
    config_path = mlflow["environment"]["MLFLOW_AUTH_CONFIG_PATH"]
    assert (COMPOSE.parent / mounts[config_path]).resolve() == AUTH_INI
    config = _auth_config(monkeypatch, AUTH_INI.read_text(), tmp_path)
    assert config.admin_password is None
    db = urlsplit(config.database_uri).path[1:]
    volume, _ = _mounted_file(db, mounts)
    assert volume in _doc(COMPOSE)["volumes"]  # a named volume: it outlives the container
    # The image has the auth extra, at the project's mlflow pin.
    with open(ROOT / "pyproject.toml", "rb") as f:
        pin = _pin(tomllib.load(f), "mlflow")
    extras = [a for run in _dockerfile_runs(DOCKER / "Dockerfile.mlflow") for argv in _pip_installs(run) for a in argv
              if a.startswith("mlflow[")]
    assert extras == [f"mlflow[auth]=={pin}"]


def test_ray_drivers_sign_in_to_mlflow_as_its_admin(raycluster, mlflow_k8s, monkeypatch, tmp_path):
    server = _env(_by_kind(mlflow_k8s, "Deployment", "mlflow")["spec"]["template"]["spec"]["containers"][0])
    config = _auth_config(monkeypatch, AUTH_INI.read_text(), tmp_path)
    # The driver runs on the head (a RayJob's entrypoint, or `ray job submit`).
    head = _env(_ray_containers(raycluster["spec"])[0])
    assert head["MLFLOW_TRACKING_USERNAME"]["value"] == config.admin_username
    assert head["MLFLOW_TRACKING_PASSWORD"]["valueFrom"] == server["MLFLOW_AUTH_ADMIN_PASSWORD"]["valueFrom"]
    # On premise: MLflow's credentials file, copied like the Ray token, checked on the head.
    onprem = _doc(ONPREM)
    assert onprem["file_mounts"].get("~/.mlflow/credentials") == "~/.mlflow/credentials"
    assert any("~/.mlflow/credentials" in c for c in onprem["head_setup_commands"])
    readme = (DEPLOY / "ray" / "README.md").read_text()
    assert "mlflow_tracking_username" in readme and "mlflow_tracking_password" in readme


def test_dashboards_and_servers_listen_inside_only(raycluster, rayjob, mlflow_k8s, ray_start):
    import ipaddress

    # On premise: the dashboard (and job API) on the head's loopback; `ray dashboard` tunnels.
    (head,) = [a for a in map(_ray_start_args, _doc(ONPREM)["head_start_ray_commands"]) if a is not None]
    assert ray_start(head)["dashboard_host"] == "127.0.0.1"
    assert "ray dashboard deploy/ray/cluster-onprem.yaml" in (DEPLOY / "ray" / "README.md").read_text()
    # Kubernetes: ClusterIP Services only, no Ingress; reached from outside by port-forward.
    for spec in (raycluster["spec"], rayjob["spec"]["rayClusterSpec"]):
        assert spec["headGroupSpec"]["serviceType"] == "ClusterIP"
        assert not spec["headGroupSpec"].get("enableIngress", False)
    for path in sorted(DEPLOY.rglob("*.yaml")):
        for doc in _docs(path):
            assert doc.get("kind") != "Ingress", path
            if doc.get("kind") == "Service":
                assert doc["spec"].get("type", "ClusterIP") == "ClusterIP", (path, doc["metadata"]["name"])
    # Compose: every published port on one address of the host, loopback unless .env says.
    raw = _doc(COMPOSE)["services"]
    published = 0
    for name, service in _compose_interpolated(raw).items():
        for port in service.get("ports", []):
            address = port.rsplit(":", 2)[0] if port.count(":") == 2 else ""
            assert address and ipaddress.ip_address(address).is_loopback, f"{name} publishes {port} on every address"
            published += 1
    assert published >= 2
    assert raw["mlflow"]["ports"] == ["${MLFLOW_BIND_ADDRESS:-127.0.0.1}:5000:5000"]
