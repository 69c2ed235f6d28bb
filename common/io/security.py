"""A run's credentials and permissions: mutual TLS per role from a per-run CA, and Zenoh's
access control, so a run accepts messages only from its own authenticated roles.

:func:`make_keystore` writes a keystore directory (mode 0700; every key 0600): the run's CA
certificate ``ca.pem``, one certificate and key per role (``<role>.pem``, ``<role>.key``; the
certificate's common name is the role, as spelled in :mod:`common.roster`) and ``acl.json``,
the run's access-control section and each role's Zenoh session id, drawn at random
(:func:`role_ids`). :func:`secure` puts a role's id, TLS files and the ACL into its
``zenoh.Config``: links are TLS only (``transport/link/protocols = ["tls"]``: a plain TCP
endpoint is refused), both ends present a certificate of the run's CA (``enable_mtls``), and
with ``default_permission = "deny"`` each process admits, from each authenticated peer, only
what that peer's role needs (:func:`access_control`), and only from a peer that has both the
role's certificate (or password) and the role's session id: another session with the role's key
is refused at ingress, and a second one with the role's id too is refused its link (Zenoh keeps
one transport per peer id). In a peer mesh every process carries the
ACL and checks its ingress, so no router is needed; in the router layout the router carries it
(every client's only link is the router's).

What Zenoh 1.10.2 requires of them (docs/security.md): the listening side's
certificate must name the address it is dialled at (an IP SAN for ``tls/127.0.0.1:…``); keys
are PKCS8 PEM; a subscriber's ``declare_subscriber`` must be admitted at the publisher.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
import secrets
from pathlib import Path

from common import keys, roster

#: The roles that get a certificate.
ROLES = (roster.LAUNCHER, roster.RECORDER, roster.FIELD, *roster.AGENTS, roster.ROUTER, roster.LIVE)
CA_FILE, ACL_FILE, PASSWORDS_FILE = "ca.pem", "acl.json", "passwords.txt"
#: How processes prove their role: a certificate (mutual TLS), or a user name and password
#: (the fallback where TLS is not wanted; Zenoh checks it on the listening side of a link only,
#: so it needs the router layout, where the router listens and knows every client).
AUTHS = ("tls", "password")
#: Certificates outlive a run by this much at most.
VALID_DAYS = 7
#: Set by a launcher for the children it starts, to the keystore it made for the run: its
#: certificates are the launcher's own, valid by construction, so :func:`secure` checks only
#: that the role's files are there and private, not the certificates again in every child
#: (docs/security.md). A process started by hand, or with another keystore, checks everything.
MADE_ENV = "TRISEEK_KEYSTORE_MADE"
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                 "liveliness_query", "declare_liveliness_subscriber"]


#: The Zenoh messages a role sends to publish on a key, by :attr:`common.keys.Publication.how`.
_PUBLISHED_WITH = {"put": ("put",), "liveliness_token": ("liveliness_token",),
                   "declare_queryable": ("declare_queryable", "reply")}


class SecurityError(RuntimeError):
    """The keystore is missing, unreadable or not this role's; the text says which file."""


#: A host name as a certificate can name it (RFC 1123 labels, dot-separated).
_HOST_NAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


def check_host(address: str) -> str:
    """``address`` as a certificate names it: an IP address or a host name (RFC 1123); else
    ``ValueError`` saying what it is not. A name Zenoh could never be dialled at would make a
    certificate no peer accepts."""
    try:
        return str(ipaddress.ip_address(address))
    except ValueError:
        pass
    if not _HOST_NAME.match(address):
        raise ValueError(f"{address!r} is neither an IP address nor a host name (letters, digits and '-' "
                         "in dot-separated labels)")
    return address


def _write_secret(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def new_zid() -> str:
    """A random Zenoh session id as Zenoh accepts it in a config's ``id``: 32 lower-case hex
    digits (16 bytes), the first not 0 (Zenoh refuses leading zeros)."""
    return secrets.choice("123456789abcdef") + secrets.token_hex(16)[1:]


#: A Zenoh session id as :func:`new_zid` draws it (Zenoh's own rule: hex, at most 16 bytes, no leading 0).
_ZID = re.compile(r"^[1-9a-f][0-9a-f]{0,31}$")


def make_keystore(directory: str | Path, run_id: str, layout: str = "peer",
                  hosts: dict[str, list[str]] | None = None) -> Path:
    """Write a run's keystore into ``directory`` (made 0700). ``hosts``: per role, the
    addresses or names it is dialled at besides 127.0.0.1 and localhost (other hosts, network
    namespaces). Returns the directory."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=VALID_DAYS)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    # (a common name is at most 64 characters; the CA's only names the run for a reader)
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"triseek run {keys.check_run_id(run_id)}"[:64])])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    (out / CA_FILE).write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for role in ROLES:
        key = ec.generate_private_key(ec.SECP256R1())
        names: list = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
        for h in (hosts or {}).get(role, []):
            h = check_host(h)
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(h)))
            except ValueError:
                names.append(x509.DNSName(h))
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
                .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName(names), critical=False)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_secret(out / f"{role}.key", key.private_bytes(serialization.Encoding.PEM,
                                                             serialization.PrivateFormat.PKCS8,
                                                             serialization.NoEncryption()))
        (out / f"{role}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    # the fallback's credentials: a random password per role, and the dictionary the router checks
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES}
    for role, pw in passwords.items():
        _write_secret(out / f"{role}.password", pw.encode())
    _write_secret(out / PASSWORDS_FILE, "".join(f"{r}:{pw}\n" for r, pw in passwords.items()).encode())
    # the CA's key is not kept: nobody can make another certificate for this run
    zids = {role: new_zid() for role in ROLES}
    _write_secret(out / ACL_FILE, json.dumps({"run": run_id, "layout": layout, "zids": zids,
                                              "access_control": access_control(run_id, zids)}, indent=1).encode())
    return out


def access_control(run_id: str, zids: dict[str, str], subject_key: str = "cert_common_names") -> dict:
    """The ACL every process of run ``run_id`` carries: per role, what it may send in (ingress);
    a process's own output (egress) is its own business. What a role may publish is
    :data:`common.keys.PUBLICATIONS`; what it may listen to and ask is here.

    Each role's subject is its name (``subject_key``: certificate common name, or user name)
    *and* its session id ``zids[role]``: Zenoh matches a subject only if all its fields match,
    so a session holding a role's key under another id gets nothing in, not even the watch."""
    root = keys.run_root(run_id)
    perms: dict[str, dict[str, list[str]]] = {
        **{a: {"declare_subscriber": [keys.all_states(run_id), keys.control(run_id), keys.clock_tick(run_id)],
               "query": [keys.field_sample(run_id)]} for a in roster.AGENTS},
        roster.FIELD: {"declare_subscriber": [keys.control(run_id)]},
        roster.RECORDER: {"declare_subscriber": [f"{root}/**"]},
        roster.LIVE: {"declare_subscriber": [f"{root}/**"]},  # it listens, and publishes nothing
        # (every agent's state: in a packet run with a radio it relays their positions to the
        # link emulator, deploy/run/launcher.py)
        roster.LAUNCHER: {"declare_subscriber": [keys.all_states(run_id), keys.all_clock_done(run_id)]},
    }
    for key, (role, how) in keys.publications(run_id).items():
        for message in _PUBLISHED_WITH[how]:
            perms[role].setdefault(message, []).append(key)
    watch = [keys.all_alive(run_id), keys.all_ready(run_id), keys.all_recorded(run_id)]
    rules, policies = [], []
    for role, allowed in perms.items():
        if role not in zids:  # a role beside the run that this keystore predates
            continue
        ids = []
        for message, exprs in allowed.items():
            rid = f"{role}-{message}"
            rules.append({"id": rid, "messages": [message], "flows": ["ingress"], "permission": "allow",
                          "key_exprs": exprs})
            ids.append(rid)
        policies.append({"id": f"policy-{role}", "rules": ids, "subjects": [f"role-{role}"]})
    # everyone may watch who is alive and ready (the readiness protocol), and our own egress is free
    rules.append({"id": "watch", "messages": ["declare_liveliness_subscriber", "liveliness_query"],
                  "flows": ["ingress"], "permission": "allow", "key_exprs": watch})
    # ("**" does not match a verbatim chunk: the lockstep clock's keys are named too)
    rules.append({"id": "egress", "messages": _ALL_MESSAGES, "flows": ["egress"], "permission": "allow",
                  "key_exprs": ["**", f"{root}/@clock/**"]})
    subjects = [{"id": f"role-{role}", subject_key: [role], "zids": [zids[role]]} for role in ROLES if role in zids]
    policies.append({"id": "policy-run", "rules": ["watch", "egress"], "subjects": [s["id"] for s in subjects]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def keystore_run(keystore: str | Path) -> str:
    """The run id a keystore was made for (its ACL names that run's keys only)."""
    path = Path(keystore) / ACL_FILE
    if not Path(keystore).is_dir():
        raise SecurityError(f"{keystore}: not a folder (a keystore is the folder triseek keystore made)")
    try:
        run = json.loads(path.read_text())["run"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise SecurityError(f"{path}: not a triseek keystore's ACL ({err})") from None
    try:
        if not isinstance(run, str):
            raise ValueError(f"a run id is text, got {run!r}")
        return keys.check_run_id(run)
    except ValueError as err:
        raise SecurityError(f"{path}: names a run id no run can have ({err})") from None


def role_ids(keystore: str | Path) -> dict[str, str]:
    """The Zenoh session id of each role of a keystore's run (``acl.json``'s ``zids``).

    Raises
    ------
    SecurityError
        The ACL is unreadable or gives no valid id to a role.
    """
    path = Path(keystore) / ACL_FILE
    try:
        zids = json.loads(path.read_text())["zids"]
        # a keystore made before a role beside the run (roster.ASIDE) existed serves every run
        # but one that wants that role
        roles = [r for r in ROLES if r not in roster.ASIDE or r in zids]
        bad = [r for r in roles if not (isinstance(zids.get(r), str) and _ZID.match(zids[r]))]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise SecurityError(f"{path}: gives the roles no Zenoh session ids ({err}); make the keystore again") from None
    if bad:
        raise SecurityError(f"{path}: no valid Zenoh session id (hex, no leading 0) for role {bad[0]!r}; make the "
                            "keystore again")
    if len(set(zids[r] for r in roles)) != len(roles):
        raise SecurityError(f"{path}: two roles have the same Zenoh session id; make the keystore again")
    return {r: zids[r] for r in roles}


def made_env(keystore: str | Path) -> dict[str, str]:
    """The environment that tells a launcher's children ``keystore`` is the one it made (:data:`MADE_ENV`)."""
    return {MADE_ENV: str(Path(keystore).resolve())}


def check_keystore(keystore: str | Path, roles=ROLES, auth: str = "tls", *, now=None,
                   certificates: bool = True) -> None:
    """Refuse a keystore ``roles`` cannot use, with the file and the fault in one sentence.

    Checked: the ACL names a run and gives every role its own Zenoh session id; for each of
    ``roles``: its files are there and its secret is readable by this user
    only; with ``auth="tls"`` also that its certificate is ``ca.pem``'s, valid now (``now``, UTC,
    default the clock's), names the role as its common name, and matches its key; and, for the
    certificates of the other roles that are present (a host holds every ``.pem``), the CA, the
    validity and the name (not with ``certificates`` false). A TLS handshake that fails says
    nothing a launcher can show: a peer just never links, so these faults are named here, before
    a session is opened.

    Raises
    ------
    SecurityError
        The first fault found.
    """
    ks = Path(keystore)
    if not ks.is_dir():
        raise SecurityError(f"{ks}: not a folder (a keystore is the folder triseek keystore made)")
    keystore_run(ks)
    role_ids(ks)
    for role in roles:
        files = _role_files(ks, role, auth)
        for what, path in files.items():
            if not path.is_file():
                raise SecurityError(f"{path}: missing from the keystore ({what} of role {role!r}); make one with "
                                    "triseek keystore")
        secret = files.get("key") or files["password"]
        mode = secret.stat().st_mode & 0o777
        if mode & 0o077:
            raise SecurityError(f"{secret}: a secret readable by others (mode {oct(mode)}); chmod 600 it")
    if auth != "password" and certificates:
        _check_certificates(ks, set(roles), now)


def _role_files(ks: Path, role: str, auth: str) -> dict[str, Path]:
    """The files of ``ks`` that ``role`` proves itself with (by ``auth``), by what they are."""
    if auth == "password":
        return {"password": ks / f"{role}.password", "dictionary": ks / PASSWORDS_FILE, "acl": ks / ACL_FILE}
    return {"ca": ks / CA_FILE, "cert": ks / f"{role}.pem", "key": ks / f"{role}.key", "acl": ks / ACL_FILE}


def _load_pem(path: Path, load):
    try:
        return load(path.read_bytes())
    except (OSError, ValueError, TypeError) as err:
        raise SecurityError(f"{path}: not a PEM file this keystore can use ({err})") from None


def _check_certificates(ks: Path, own: set[str], now) -> None:
    """:func:`check_keystore`'s certificate checks: ``own`` roles' certificates against their keys."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import NameOID

    now = now or datetime.datetime.now(datetime.timezone.utc)
    ca = _load_pem(ks / CA_FILE, x509.load_pem_x509_certificate)
    for role in ROLES:
        path = ks / f"{role}.pem"
        if role not in own and not path.is_file():
            continue  # another host's role: its certificate need not be here
        cert = _load_pem(path, x509.load_pem_x509_certificate)
        if now < cert.not_valid_before_utc:
            raise SecurityError(f"{path}: not valid before {cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC "
                                "(is this host's clock right?)")
        if now > cert.not_valid_after_utc:
            raise SecurityError(f"{path}: expired on {cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC; make a new "
                                f"keystore (certificates are valid {VALID_DAYS} days)")
        names = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
        if names != [role]:
            raise SecurityError(f"{path}: its common name is {', '.join(map(repr, names)) or 'missing'}, not "
                                f"{role!r}: the certificate of another role; peers would refuse it")
        try:
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature):
            raise SecurityError(f"{path}: not signed by this keystore's {CA_FILE} (a certificate of another "
                                "keystore?); make the keystore again") from None
        if role in own:
            key_path = ks / f"{role}.key"
            key = _load_pem(key_path, lambda data: serialization.load_pem_private_key(data, None))
            if key.public_key().public_numbers() != cert.public_key().public_numbers():
                raise SecurityError(f"{key_path}: not the key of {path} (the key of another role or keystore?)")


def secure(conf, keystore: str | Path, role: str, carries_acl: bool = True, auth: str = "tls",
           link: str = "tls") -> None:
    """Make ``conf`` speak only mutual TLS as ``role`` -- over TCP (``link`` ``"tls"``) or QUIC
    (``"quic"``, TLS 1.3 over UDP) --, with the role's Zenoh session id, and enforce the run's ACL.

    Parameters
    ----------
    conf : zenoh.Config
        The configuration to change, in place.
    keystore : str or Path
        The run's keystore (:func:`make_keystore`).
    role : str
        The role whose certificate and key (or password) are used.
    carries_acl : bool
        Enforce the run's ACL on this process's ingress (not for a router's clients).
    auth : str
        ``"tls"`` (a certificate) or ``"password"`` (the role's password over TCP).
    link : str
        ``"tls"`` or ``"quic"``: the only link protocol the session opens (both read their
        certificates from ``transport/link/tls``).

    Raises
    ------
    SecurityError
        :func:`check_keystore`'s: a file missing, unreadable, readable by others, a certificate
        expired, of another CA or role.
    """
    ks = Path(keystore)
    check_keystore(ks, (role,), auth, certificates=os.environ.get(MADE_ENV) != made_env(ks)[MADE_ENV])
    files = _role_files(ks, role, auth)
    try:
        doc = json.loads(files["acl"].read_text())
        zids = role_ids(ks)
        acl = access_control(doc["run"], zids, "usernames") if auth == "password" else doc["access_control"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise SecurityError(f"{files['acl']}: not a triseek ACL ({err})") from None
    # the one id the ACL admits this role under: a process of the role opened again is the same session to its
    # peers; and stamped, whatever a config file says: the coordinator and the judge tell a
    # role's session by the id in its samples' timestamps
    conf.insert_json5("id", json.dumps(zids[role]))
    conf.insert_json5("timestamping/enabled", "true")
    if auth == "password":
        conf.insert_json5("transport/link/protocols", json.dumps(["tcp"]))
        conf.insert_json5("transport/auth/usrpwd", json.dumps({
            "user": role, "password": files["password"].read_text().strip(), "dictionary_file": str(files["dictionary"])}))
        if carries_acl:
            conf.insert_json5("access_control", json.dumps(acl))
        return
    tls = {"root_ca_certificate": str(files["ca"]), "listen_private_key": str(files["key"]),
           "listen_certificate": str(files["cert"]), "connect_private_key": str(files["key"]),
           "connect_certificate": str(files["cert"]), "enable_mtls": True, "verify_name_on_connect": True}
    if link not in ("tls", "quic"):
        raise ValueError(f"link must be tls or quic, got {link!r}")
    conf.insert_json5("transport/link/protocols", json.dumps([link]))
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    if carries_acl:
        conf.insert_json5("access_control", json.dumps(acl))
