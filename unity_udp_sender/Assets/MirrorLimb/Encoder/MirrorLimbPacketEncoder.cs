// MirrorLimb UDP hand packet encoder: plain C#, no UnityEngine types, so it compiles with
// Mono's mcs and is tested against the same golden packets as the Python decoder.
//
// MirrorLimb v1 packet, 772 bytes, little-endian (docs/protocol.md has the full table):
//   0   "MLHP"            magic
//   4   uint8             version = 1
//   5   uint8             hand id (0 left, 1 right)
//   6   uint16            flags (0)
//   8   uint64            sequence number
//   16  uint64            sender timestamp, ns (monotonic)
//   24  uint32            joint validity mask (bit i = OpenXR joint i)
//   28  26 x 7 float32    px py pz qx qy qz qw per joint, Unity frame, OpenXR joint order
//   756 16 bytes          HMAC-SHA256(key, bytes[0..756))[0..16)
// key = HMAC-SHA256(key: UTF-8 token, message: "mirrorlimb-udp-v1").
//
// RealMirror legacy packet, 729 bytes: uint8 hand id, then the 26 x 7 float32 joints.

using System;
using System.Runtime.InteropServices;
using System.Security.Cryptography;
using System.Text;

namespace MirrorLimb
{
    public sealed class MirrorLimbPacketEncoder : IDisposable
    {
        public const int JointCount = 26;
        public const int FloatsPerJoint = 7;
        public const int HeaderSize = 28;
        public const int BodySize = HeaderSize + JointCount * FloatsPerJoint * 4; // 756
        public const int TagSize = 16;
        public const int PacketSize = BodySize + TagSize; // 772
        public const int LegacyPacketSize = 1 + JointCount * FloatsPerJoint * 4; // 729
        public const byte Version = 1;
        public const uint AllValid = (1u << JointCount) - 1u;
        public static readonly byte[] Magic = { (byte)'M', (byte)'L', (byte)'H', (byte)'P' };
        public static readonly byte[] KeyContext = Encoding.ASCII.GetBytes("mirrorlimb-udp-v1");

        // Reinterprets a float's bits without allocating (BitConverter.GetBytes allocates).
        [StructLayout(LayoutKind.Explicit)]
        private struct FloatBits
        {
            [FieldOffset(0)] public float F;
            [FieldOffset(0)] public uint U;
        }

        private readonly HMACSHA256 _hmac;
        private bool _disposed;

        /// <summary>An encoder keyed with the 32-byte packet key (see <see cref="DeriveKey"/>).</summary>
        public MirrorLimbPacketEncoder(byte[] key)
        {
            if (key == null || key.Length == 0)
                throw new ArgumentException("the packet key must not be empty", "key");
            _hmac = new HMACSHA256(key);
        }

        /// <summary>An encoder keyed from the daemon's token.</summary>
        public static MirrorLimbPacketEncoder FromToken(string token)
        {
            return new MirrorLimbPacketEncoder(DeriveKey(token));
        }

        /// <summary>key = HMAC-SHA256(key: UTF-8 bytes of the token, message: "mirrorlimb-udp-v1").</summary>
        public static byte[] DeriveKey(string token)
        {
            if (string.IsNullOrEmpty(token))
                throw new ArgumentException("the token must not be empty", "token");
            using (var h = new HMACSHA256(new UTF8Encoding(false).GetBytes(token)))
            {
                return h.ComputeHash(KeyContext);
            }
        }

        /// <summary>
        /// Writes one MirrorLimb v1 packet into <paramref name="output"/> (at least 772 bytes) and
        /// returns its length. <paramref name="joints"/> holds 26 x 7 floats (px, py, pz, qx, qy,
        /// qz, qw per joint, metres, Unity frame, OpenXR joint order); joints whose bit is clear in
        /// <paramref name="validMask"/> should hold zeros (the values must still be finite).
        /// </summary>
        public int Encode(byte handId, ulong seq, ulong timestampNs, uint validMask, float[] joints, byte[] output)
        {
            if (_disposed) throw new ObjectDisposedException("MirrorLimbPacketEncoder");
            if (handId > 1) throw new ArgumentOutOfRangeException("handId", "0 (left) or 1 (right)");
            if ((validMask & ~AllValid) != 0) throw new ArgumentOutOfRangeException("validMask", "26 bits");
            CheckBuffers(joints, output, PacketSize);
            Buffer.BlockCopy(Magic, 0, output, 0, 4);
            output[4] = Version;
            output[5] = handId;
            output[6] = 0;
            output[7] = 0;
            WriteUInt64(output, 8, seq);
            WriteUInt64(output, 16, timestampNs);
            WriteUInt32(output, 24, validMask);
            WriteJoints(joints, output, HeaderSize);
            byte[] tag = _hmac.ComputeHash(output, 0, BodySize);
            Buffer.BlockCopy(tag, 0, output, BodySize, TagSize);
            return PacketSize;
        }

        /// <summary>Writes RealMirror's unauthenticated 729-byte packet; returns its length.</summary>
        public static int EncodeLegacy(byte handId, float[] joints, byte[] output)
        {
            if (handId > 1) throw new ArgumentOutOfRangeException("handId", "0 (left) or 1 (right)");
            CheckBuffers(joints, output, LegacyPacketSize);
            output[0] = handId;
            WriteJoints(joints, output, 1);
            return LegacyPacketSize;
        }

        private static void CheckBuffers(float[] joints, byte[] output, int size)
        {
            if (joints == null || joints.Length != JointCount * FloatsPerJoint)
                throw new ArgumentException("joints must hold 26 x 7 floats", "joints");
            if (output == null || output.Length < size)
                throw new ArgumentException("output must hold " + size + " bytes", "output");
        }

        private static void WriteJoints(float[] joints, byte[] output, int offset)
        {
            var bits = new FloatBits();
            for (int i = 0; i < joints.Length; i++)
            {
                bits.F = joints[i];
                WriteUInt32(output, offset + 4 * i, bits.U);
            }
        }

        private static void WriteUInt32(byte[] b, int o, uint v)
        {
            b[o] = (byte)v;
            b[o + 1] = (byte)(v >> 8);
            b[o + 2] = (byte)(v >> 16);
            b[o + 3] = (byte)(v >> 24);
        }

        private static void WriteUInt64(byte[] b, int o, ulong v)
        {
            WriteUInt32(b, o, (uint)v);
            WriteUInt32(b, o + 4, (uint)(v >> 32));
        }

        public void Dispose()
        {
            if (_disposed) return;
            _disposed = true;
            ((IDisposable)_hmac).Dispose();
        }
    }
}
