# The td3fd cluster on Kubernetes: `kubectl apply -k deploy/k8s` (after writing token.env and
# tls/, below).
#
#   replay-server  StatefulSet, 1 replica, a persistent volume for demonstrations and snapshots;
#                  an init container records the expert's demonstrations on first start
#   learner        StatefulSet, 1 replica, a persistent volume for checkpoints and TensorBoard logs
#   actor          Deployment: `kubectl -n td3fd scale deployment/actor --replicas=N`
#   td3fd-config   ConfigMap: world, limiter, learner overrides and the learner's TOML
#   td3fd-token    Secret, generated from token.env (not in git):
#                    printf 'token=%s\n' "$(od -An -N24 -tx1 /dev/urandom | tr -d ' \n')" > deploy/k8s/token.env
#   td3fd-tls-*    one Secret of type kubernetes.io/tls per role (ca.crt, tls.crt, tls.key:
#                  cert-manager's layout), generated from tls/ (not in git) by
#                    td3fd certs --out deploy/k8s/tls
#                  replay-server and learner: server and client; actor: client only, so that an
#                  actor's key cannot serve as either service. tls/ca/ca.key (the CA's key) and
#                  tls/operator/ (the host's client certificate: td3fd status, grpcurl) go into
#                  no Secret. With cert-manager instead: delete the generators below and issue a
#                  Certificate per role with that secretName: replay-server and learner with
#                  usages [server auth, client auth], dnsNames <service>, <service>.td3fd.svc,
#                  localhost and ipAddresses 127.0.0.1 (the probes); actor with [client auth].
#
# Images: td3fd:latest and td3fd-replay-server:latest (deploy/build.sh); push them to your
# registry and set `images:` below (or `kustomize edit set image`).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: td3fd
resources:
  - namespace.yaml
  - config.yaml
  - replay-server.yaml
  - learner.yaml
  - actor.yaml
secretGenerator:
  - name: td3fd-token
    envs: [token.env]
  - name: td3fd-tls-replay-server
    type: kubernetes.io/tls
    files: [tls/replay-server/ca.crt, tls/replay-server/tls.crt, tls/replay-server/tls.key]
  - name: td3fd-tls-learner
    type: kubernetes.io/tls
    files: [tls/learner/ca.crt, tls/learner/tls.crt, tls/learner/tls.key]
  - name: td3fd-tls-actor
    type: kubernetes.io/tls
    files: [tls/actor/ca.crt, tls/actor/tls.crt, tls/actor/tls.key]
generatorOptions:
  disableNameSuffixHash: true
images:
  - name: td3fd
    newTag: latest
  - name: td3fd-replay-server
    newTag: latest
