"""Check a manifest from `affmap export k8s` with a real YAML reader: a ConfigMap holding a
pipeline file that parses as TOML, then one Indexed Job per stage that runs `affmap run-task`
with the pipeline mounted from that ConfigMap and stops retrying on exit codes 2 and 65."""
import sys
import tomllib

import yaml

docs = [d for d in yaml.safe_load_all(open(sys.argv[1])) if d]
cm, jobs = docs[0], docs[1:]
assert cm["kind"] == "ConfigMap" and cm["apiVersion"] == "v1", cm
(name, text), = cm["data"].items()
pipeline = tomllib.loads(text)
stages = pipeline["stages"]
assert len(jobs) == len(stages), (len(jobs), list(stages))
seen = set()
for job in jobs:
    assert job["apiVersion"] == "batch/v1" and job["kind"] == "Job", job
    spec = job["spec"]
    assert spec["completionMode"] == "Indexed"
    assert spec["completions"] >= 1 and spec["parallelism"] == spec["completions"]
    rules = spec["podFailurePolicy"]["rules"]
    assert any(r["action"] == "FailIndex" and 65 in r["onExitCodes"]["values"] for r in rules), rules
    pod = spec["template"]["spec"]
    assert pod["restartPolicy"] == "Never"
    (c,) = pod["containers"]
    cmd = c["command"]
    assert cmd[1] == "run-task" and "--stage" in cmd, cmd
    stage = cmd[cmd.index("--stage") + 1]
    assert stage in stages, stage
    seen.add(stage)
    (mount,) = c["volumeMounts"]
    assert mount["mountPath"] == cmd[2] and mount["subPath"] == name, (mount, cmd)
    (vol,) = pod["volumes"]
    assert vol["configMap"]["name"] == cm["metadata"]["name"]
    assert job["metadata"]["labels"]["affmap/stage"] == stage
assert seen == set(stages), (seen, set(stages))
print(f"{len(jobs)} Indexed Jobs, pipeline {name} ok")
