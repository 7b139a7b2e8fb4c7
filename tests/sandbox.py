"""Run a command under the unit's process restrictions, without systemd as PID 1.

``python tests/sandbox.py POLICY.json -- CMD ARGS...`` sets, in this order and as systemd
does for the unit, ``UMask=0077``, ``NoNewPrivileges=yes``, an empty capability set
(bounding, permitted, effective, inheritable: ``CapabilityBoundingSet=``),
``MemoryDenyWriteExecute=yes`` (the kernel's own PR_SET_MDWE, which refuses what
systemd's seccomp version refuses and more) and a seccomp filter built with libseccomp:
the system calls listed in the policy file allowed, every other one failing with EPERM
(``SystemCallFilter=`` + ``SystemCallErrorNumber=EPERM``, native architecture only),
``socket()`` only for the listed address families (``RestrictAddressFamilies=``); then
executes the command. A test double for systemd's executor, used because no systemd
manager runs here; what it cannot reproduce is listed in tests/test_systemd_unit.py.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import sys

PR_SET_NO_NEW_PRIVS, PR_CAPBSET_DROP, PR_SET_MDWE = 38, 24, 65
PR_MDWE_REFUSE_EXEC_GAIN = 1
SCMP_ACT_ALLOW = 0x7FFF0000
SCMP_CMP_EQ = 4
EPERM = 1


class _ArgCmp(ctypes.Structure):
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int), ("datum_a", ctypes.c_uint64),
                ("datum_b", ctypes.c_uint64)]


class _CapHeader(ctypes.Structure):
    _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]


class _CapData(ctypes.Structure):
    _fields_ = [("effective", ctypes.c_uint32), ("permitted", ctypes.c_uint32),
                ("inheritable", ctypes.c_uint32)]


def _check(rc: int, what: str) -> None:
    if rc != 0:
        raise OSError(ctypes.get_errno(), f"sandbox: {what} failed")


def drop_capabilities(libc: ctypes.CDLL) -> None:
    for cap in range(64):
        libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0)  # EINVAL past the last capability
    header = _CapHeader(0x20080522, 0)  # _LINUX_CAPABILITY_VERSION_3
    data = (_CapData * 2)()
    _check(libc.capset(ctypes.byref(header), data), "capset")


def seccomp_filter(allowed: list[str], families: list[int]) -> None:
    lib = ctypes.CDLL(ctypes.util.find_library("seccomp") or "libseccomp.so.2", use_errno=True)
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = [ctypes.c_uint32]
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int,
                                           ctypes.c_uint, ctypes.POINTER(_ArgCmp)]
    lib.seccomp_load.argtypes = [ctypes.c_void_p]
    ctx = lib.seccomp_init(0x00050000 | EPERM)  # SCMP_ACT_ERRNO(EPERM)
    for name in allowed:
        nr = lib.seccomp_syscall_resolve_name(name.encode())
        if nr < 0 or name == "socket":
            continue  # not on this architecture / socket() is restricted below
        _check(lib.seccomp_rule_add_array(ctx, SCMP_ACT_ALLOW, nr, 0, None), f"allow {name}")
    if "socket" in allowed:
        nr = lib.seccomp_syscall_resolve_name(b"socket")
        for family in families:
            cmp = _ArgCmp(0, SCMP_CMP_EQ, family, 0)
            _check(lib.seccomp_rule_add_array(ctx, SCMP_ACT_ALLOW, nr, 1, ctypes.byref(cmp)),
                   f"socket family {family}")
    _check(lib.seccomp_load(ctx), "seccomp_load")


def main(argv: list[str]) -> None:
    policy_path, sep, *cmd = argv
    assert sep == "--" and cmd, "usage: sandbox.py POLICY.json -- CMD ARGS..."
    with open(policy_path) as f:
        policy = json.load(f)
    libc = ctypes.CDLL(None, use_errno=True)
    os.umask(0o077)
    _check(libc.prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0), "no_new_privs")
    drop_capabilities(libc)
    _check(libc.prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0), "PR_SET_MDWE")
    seccomp_filter(policy["syscalls"], policy["families"])
    os.execv(cmd[0], cmd)


if __name__ == "__main__":
    main(sys.argv[1:])
