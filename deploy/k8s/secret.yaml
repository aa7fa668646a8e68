# The shared token. Replace the value (or delete this file from the kustomization and run:
#   kubectl -n dexopt create secret generic dexopt-token --from-file=token=./token).
# For Postgres, add a key `db-url` (postgres://user:password@host:5432/dexopt); without it
# the coordinator uses SQLite on its persistent volume.
apiVersion: v1
kind: Secret
metadata:
  name: dexopt-token
  namespace: dexopt
type: Opaque
stringData:
  token: CHANGE-ME-to-a-long-random-string
