#!/usr/bin/env python3
"""The compose cluster as a Docker swarm stack: reads the output of `docker compose config` (the
compose file with its variables, anchors and relative paths resolved) on stdin and writes a stack
file for `docker stack deploy` on stdout. Run by deploy/swarm.sh; see it for the why.

What changes, and why (`docker stack deploy` takes the Compose file format 3, not the Compose
specification that `docker compose` reads):
  - depends_on is dropped: swarm starts every service at once and refuses the long form with its
    conditions ("depends_on must be a list"). Every td3fd process retries what it waits for (the
    certificates, the demonstrations, the replay server, the learner) or exits and is restarted.
  - restart becomes deploy.restart_policy: "no" (the one-shot certs and demos jobs) becomes
    on-failure, so that a job that finished stays finished; unless-stopped becomes any.
  - scale becomes deploy.replicas (`docker service scale <stack>_actor=N` scales afterwards).
  - services are found by DNS round robin (endpoint_mode dnsrr), not by a virtual IP: swarm's
    virtual IPs and its ingress routing mesh need the kernel's IPVS, which many VMs and CI
    machines lack (/proc/sys/net/ipv4/vs missing); then a service name resolves but nothing
    answers behind it.
  - a port published on 127.0.0.1 is published in host mode on the node that runs the task:
    swarm cannot bind a published port to one address, so it listens on every interface. Every
    listener speaks mTLS and wants the token; firewall the ports if the nodes are reachable.
  - services of a profile are left out unless the profile is named (--profile P).
"""

import argparse
import json
import sys

try:
    import yaml
except ImportError:
    sys.exit("swarm-stack.py: needs PyYAML (python3 -m pip install pyyaml, or Debian's python3-yaml)")

RESTART = {"no": "on-failure", "on-failure": "on-failure", "always": "any", "unless-stopped": "any"}


def port(spec):
    """A published port in the long syntax swarm takes, from compose's short or long form."""
    if isinstance(spec, dict):
        out = {"target": int(spec["target"]), "protocol": spec.get("protocol", "tcp"), "mode": "host"}
        if spec.get("published") not in (None, ""):
            out["published"] = int(spec["published"])
        return out
    text, _, protocol = str(spec).partition("/")
    parts = text.split(":")
    target = int(parts[-1])
    published = int(parts[-2]) if len(parts) >= 2 and parts[-2] else None
    out = {"target": target, "protocol": protocol or "tcp", "mode": "host"}
    if published is not None:
        out["published"] = published
    return out


def stack(config, profiles):
    services = {}
    for name, service in config.get("services", {}).items():
        wanted = service.pop("profiles", None)
        if wanted and not set(wanted) & profiles:
            continue
        service.pop("depends_on", None)
        service.pop("container_name", None)
        deploy = service.setdefault("deploy", {})
        deploy.setdefault("endpoint_mode", "dnsrr")
        restart = service.pop("restart", "no")
        deploy.setdefault("restart_policy", {"condition": RESTART.get(str(restart), "any"), "delay": "5s"})
        scale = service.pop("scale", None)
        if scale is not None:
            deploy.setdefault("replicas", int(scale))
        if "ports" in service:
            service["ports"] = [port(p) for p in service["ports"]]
        services[name] = service
    used = {v.split(":")[0] if isinstance(v, str) else v.get("source") for s in services.values() for v in s.get("volumes", [])}
    volumes = {k: v for k, v in (config.get("volumes") or {}).items() if k in used}
    for volume in volumes.values():
        if volume:
            volume.pop("name", None)  # compose's project-prefixed name; the stack prefixes its own
    return {"version": "3.8", "services": services, "volumes": volumes}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--profile", action="append", default=[], help="a compose profile to include (repeatable)")
    args = parser.parse_args()
    config = yaml.safe_load(sys.stdin)
    if not isinstance(config, dict) or "services" not in config:
        sys.exit("swarm-stack.py: stdin is not the output of `docker compose config` (no services)")
    json.dump(stack(config, set(args.profile)), sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
