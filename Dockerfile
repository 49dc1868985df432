# odufinder-server image. Both stages install exactly scripts/install-deps.sh (the script itself
# runs here, so the image and the README's set-up cannot drift apart). No Docker engine runs on
# the development machines: CI checks this file's structure (tests/deploy_check.py), not a build.
FROM debian:12 AS build
COPY scripts/install-deps.sh /src/scripts/install-deps.sh
RUN bash /src/scripts/install-deps.sh
COPY . /src
RUN cd /src && cmake --preset release -DODU_BUILD_BENCH=OFF \
    && cmake --build --preset release --target odufinder odufinder-server

FROM debian:12
COPY scripts/install-deps.sh /tmp/install-deps.sh
RUN bash /tmp/install-deps.sh && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --create-home --home-dir /var/lib/odufinder odu
COPY --from=build /src/build/release/server/odufinder-server /usr/local/bin/odufinder-server
COPY --from=build /src/build/release/cli/odufinder /usr/local/bin/odufinder
COPY deploy/server.toml /etc/odufinder/server.toml
# Pixel limit of OpenCV's own decoder guard, above the server's header check (40 MP).
ENV OPENCV_IO_MAX_IMAGE_PIXELS=40000000
# glibc's heap on transparent huge pages: start-up of a large library 1.3x faster, fewer page
# faults (docs/BENCHMARKS.md, "Start-up of a large library").
ENV GLIBC_TUNABLES=glibc.malloc.hugetlb=1
USER odu
VOLUME ["/var/lib/odufinder"]
EXPOSE 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s \
  CMD ["/usr/local/bin/odufinder", "health", "--server", "localhost:50051", \
       "--tls-ca", "/etc/odufinder/tls/ca.pem", "--deadline", "2"]
ENTRYPOINT ["/usr/local/bin/odufinder-server", "--config", "/etc/odufinder/server.toml"]
