# td3fd images. The build context is the folder deploy/build.sh stages (bin/ and lib/), not the
# repository: the binaries are built once by cargo on the build machine, and each image holds
# only what its processes load.
#
#   replay-server  the replay-server binary and the health probe (no libtorch)
#   td3fd          the td3fd binary (learner, actor, record-demos, status, eval), the health
#                  probe and the libtorch CPU libraries it links
#   prometheus     Debian's prometheus binary, for compose's monitoring profile (its
#                  configuration is deploy/prometheus/, mounted)
#
# BASE_IMAGE is any Debian bookworm image: debian:bookworm-slim where a registry is reachable,
# or the one deploy/base-image.sh makes with debootstrap where none is.
ARG BASE_IMAGE=debian:bookworm-slim

FROM ${BASE_IMAGE} AS runtime
# One unprivileged user, the same UID in every image: iceoryx2 shared memory between containers
# needs the same user on both sides. /data holds the mount points of the named volumes, owned by
# that user so that a fresh volume takes the ownership (the certs job mounts one per role under
# /data/tls; each service mounts its own role's at /data/tls).
RUN groupadd --gid 10001 td3fd \
 && useradd --uid 10001 --gid 10001 --home-dir /data --no-create-home --shell /usr/sbin/nologin td3fd \
 && mkdir -p /data/demos /data/replay /data/tls/ca /data/tls/replay-server /data/tls/learner /data/tls/actor /data/tls/operator /data/learner/checkpoints /data/learner/tensorboard /data/learner/policies /tmp/iceoryx2 \
 && chown -R td3fd:td3fd /data /tmp/iceoryx2
WORKDIR /data

FROM runtime AS replay-server
COPY bin/replay-server bin/td3fd-health /usr/local/bin/
ENV TD3FD_REPLAY_ADDR=0.0.0.0:50051 \
    TD3FD_REPLAY_METRICS_ADDR=0.0.0.0:9151
EXPOSE 50051 9151
USER td3fd
HEALTHCHECK --interval=5s --timeout=5s --start-period=120s --retries=6 \
  CMD ["td3fd-health", "http://127.0.0.1:50051", "--service", "td3fd.v1.ReplayService"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["replay-server"]

FROM runtime AS td3fd
COPY lib/ /opt/td3fd/lib/
COPY bin/td3fd bin/td3fd-health /usr/local/bin/
ENV LD_LIBRARY_PATH=/opt/td3fd/lib \
    TD3FD_LEARNER_ADDR=0.0.0.0:50052 \
    TD3FD_LEARNER_METRICS_ADDR=0.0.0.0:9152 \
    TD3FD_ACTOR_METRICS_ADDR=0.0.0.0:9153
EXPOSE 50052 9152 9153
USER td3fd
STOPSIGNAL SIGTERM
ENTRYPOINT ["td3fd"]

FROM runtime AS prometheus
COPY bin/prometheus /usr/local/bin/
RUN mkdir -p /prometheus && chown td3fd:td3fd /prometheus
EXPOSE 9090
USER td3fd
STOPSIGNAL SIGTERM
# The services' /metrics want the token: it goes from the environment into a file only this user
# reads, which prometheus.yml names (authorization.credentials_file).
ENTRYPOINT ["/bin/sh", "-c", "umask 077 && printf '%s' \"$TD3FD_TOKEN\" > /tmp/td3fd-token && exec prometheus --config.file=/etc/prometheus/prometheus.yml --storage.tsdb.path=/prometheus --web.listen-address=0.0.0.0:9090 \"$@\"", "prometheus"]
