# odufinder image: builds with the same package list as scripts/install-deps.sh (the script
# itself runs here, so the two cannot drift). No Docker engine runs on the development
# machines, so this file is not exercised by CI.
FROM debian:12 AS build
COPY scripts/install-deps.sh /src/scripts/install-deps.sh
RUN bash /src/scripts/install-deps.sh
COPY . /src
RUN cd /src && cmake --preset release -DODU_BUILD_BENCH=OFF && cmake --build --preset release

FROM debian:12
COPY scripts/install-deps.sh /tmp/install-deps.sh
RUN bash /tmp/install-deps.sh && useradd --system --create-home odu
COPY --from=build /src/build/release/cli/odufinder /usr/local/bin/odufinder
USER odu
ENTRYPOINT ["/usr/local/bin/odufinder"]
