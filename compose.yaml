# One container per goalreach process, all joining the router container. Build: docker compose build.
# Real time by default; GOALREACH_SPEED scales robot time. The mission service publishes the dashboard on 8080.
# Every process restarts on its own (restart: unless-stopped), so the safety layers must not depend on the
# others being up (README "Fail safe"): the supervisor keeps its latch in the supervisor-state volume.
# The API token must come from the environment: `GOALREACH_API_TOKEN=... docker compose up`.
x-goalreach: &goalreach
  build:
    context: .
    dockerfile: deploy/Dockerfile
  image: goalreach:latest
  restart: unless-stopped
  depends_on: [router]
  environment: &env
    GOALREACH_ROBOT_ID: r1
    GOALREACH_ZENOH_MODE: client
    GOALREACH_ZENOH_CONNECT: tcp/router:7447
    GOALREACH_CLOCK: realtime
    GOALREACH_SPEED: "1.0"
    GOALREACH_TERRAIN: asphalt

services:
  router:
    <<: *goalreach
    depends_on: []
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]
  robot:
    <<: *goalreach
    command: ["service", "robot"]
  camera:
    <<: *goalreach
    command: ["service", "camera"]
  localization:
    <<: *goalreach
    command: ["service", "localization"]
    environment:
      <<: *env
      GOALREACH_LOCALIZATION: stereo
  planner:
    <<: *goalreach
    command: ["service", "planner"]
  actuator:
    <<: *goalreach
    command: ["service", "actuator"]
  supervisor:
    <<: *goalreach
    command: ["service", "supervisor"]
    environment:
      <<: *env
      GOALREACH_STATE_DIR: /state
    volumes: ["supervisor-state:/state"]
  mission:
    <<: *goalreach
    command: ["service", "mission"]
    environment:
      <<: *env
      GOALREACH_HTTP_HOST: 0.0.0.0
      GOALREACH_HTTP_PORT: "8080"
      GOALREACH_API_TOKEN: ${GOALREACH_API_TOKEN:?set GOALREACH_API_TOKEN to the API token}
      GOALREACH_DB_PATH: /data/mission.sqlite3
    volumes: ["mission-data:/data"]
    ports: ["8080:8080"]

volumes:
  mission-data: {}
  supervisor-state: {}
