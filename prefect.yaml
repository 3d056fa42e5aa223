# Deployments of mocap-archive for a Prefect server with process work pools.
# One machine: `mocap-archive serve --inbox DIR --archive DIR` runs the same two
# schedules with the embedded server. Several machines: see README.md, "Scheduling".
name: mocap-archive
prefect-version: 3.9.0

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $MOCAP_ARCHIVE_HOME }}"

deployments:
  - name: nightly-inbox-ingest
    description: Archive every new session folder of the inbox (C3D + session.yaml).
    entrypoint: flows/deployments.py:ingest_inbox
    parameters:
      inbox: "{{ $MOCAP_ARCHIVE_INBOX }}"
      archive_root: "{{ $MOCAP_ARCHIVE_ROOT }}"
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
    work_pool:
      name: mocap-archive
      work_queue_name: ingest

  - name: weekly-fixity-audit
    description: Re-hash every package; record the audit in the catalog.
    entrypoint: flows/deployments.py:fixity_audit
    parameters:
      archive_root: "{{ $MOCAP_ARCHIVE_ROOT }}"
    schedules:
      - cron: "0 3 * * 0"
        timezone: UTC
    work_pool:
      name: mocap-archive
      work_queue_name: fixity
