#!/bin/sh
# The secrets of docker/compose.yaml, with fresh random passwords, in docker/secrets/ (or the
# folder given): the Zenoh router's credentials file, one Zenoh client config a process
# account, the API's bearer token, and docker/.env with the PostgreSQL password. Refuses to overwrite.
#
# The folder is 0700 (only you on the host reach it); the files are 0644, since compose
# bind-mounts each file alone and the containers run as uid 10001, who must read them.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out=${1:-"$here/secrets"}
env_file=${2:-"$here/.env"}
if [ -e "$out/credentials.txt" ] || [ -e "$env_file" ]; then
    echo "make-secrets.sh: $out/credentials.txt or $env_file exists; remove them to make new ones" >&2
    exit 2
fi
secret() { od -An -tx1 -N16 /dev/urandom | tr -d ' \n'; }
umask 077
mkdir -p "$out"
chmod 0700 "$out"
umask 022
: >"$out/credentials.txt"
for user in satellite estimator diagnose record operator; do
    password=$(secret)
    printf '%s:%s\n' "$user" "$password" >>"$out/credentials.txt"
    cat >"$out/zenoh-$user.json5" <<JSON
{
  mode: "client",
  connect: { endpoints: ["tcp/zenoh-router:7447"] },
  scouting: { multicast: { enabled: false } },
  transport: { auth: { usrpwd: { user: "$user", password: "$password" } } },
}
JSON
done
secret >"$out/api-token"
umask 077
printf 'POSTGRES_PASSWORD=%s\n' "$(secret)" >"$env_file"
echo "secrets written to $out and $env_file"
