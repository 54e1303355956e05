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
#   td3fd-tls      Secret of type kubernetes.io/tls (ca.crt, tls.crt, tls.key: cert-manager's layout),
#                  generated from tls/ (not in git); every pod serves and connects with mTLS:
#                    td3fd certs --out deploy/k8s/tls
#                  With cert-manager instead: delete the td3fd-tls generator below and issue a
#                  Certificate with secretName td3fd-tls, usages [server auth, client auth] and
#                  dnsNames replay-server, learner, localhost (ipAddresses 127.0.0.1, for the probes).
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
  - name: td3fd-tls
    type: kubernetes.io/tls
    files: [tls/ca.crt, tls/tls.crt, tls/tls.key]
generatorOptions:
  disableNameSuffixHash: true
images:
  - name: td3fd
    newTag: latest
  - name: td3fd-replay-server
    newTag: latest
