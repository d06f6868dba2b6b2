// Test driver for MirrorLimbPacketEncoder (not part of the Unity app): reads a golden input
// file (see tests/golden/make_hand_packets.py for the format), encodes it and writes the packet.
//   mono EncoderGoldenDriver.exe INPUT.txt OUTPUT.bin

using System;
using System.Collections.Generic;
using System.Globalization;
using System.IO;
using System.Runtime.InteropServices;
using System.Text;
using MirrorLimb;

public static class EncoderGoldenDriver
{
    [StructLayout(LayoutKind.Explicit)]
    private struct FloatBits
    {
        [FieldOffset(0)] public float F;
        [FieldOffset(0)] public uint U;
    }

    public static int Main(string[] args)
    {
        if (args.Length != 2)
        {
            Console.Error.WriteLine("usage: EncoderGoldenDriver INPUT.txt OUTPUT.bin");
            return 2;
        }
        string kind = null, token = null;
        byte hand = 0;
        ulong seq = 0, tNs = 0;
        uint mask = 0;
        var joints = new List<float>();
        foreach (string raw in File.ReadAllLines(args[0], new UTF8Encoding(false)))
        {
            string line = raw.TrimEnd('\r');
            if (line.Length == 0) continue;
            int sp = line.IndexOf(' ');
            string name = line.Substring(0, sp), value = line.Substring(sp + 1);
            switch (name)
            {
                case "kind": kind = value; break;
                case "hand": hand = byte.Parse(value, CultureInfo.InvariantCulture); break;
                case "seq": seq = ulong.Parse(value, CultureInfo.InvariantCulture); break;
                case "t_ns": tNs = ulong.Parse(value, CultureInfo.InvariantCulture); break;
                case "mask": mask = uint.Parse(value, CultureInfo.InvariantCulture); break;
                case "token": token = value; break;
                case "joint":
                    foreach (string word in value.Split(' '))
                    {
                        var bits = new FloatBits();
                        bits.U = uint.Parse(word, NumberStyles.HexNumber, CultureInfo.InvariantCulture);
                        joints.Add(bits.F);
                    }
                    break;
                default:
                    Console.Error.WriteLine("unknown line: " + line);
                    return 2;
            }
        }
        var output = new byte[MirrorLimbPacketEncoder.PacketSize];
        int n;
        if (kind == "legacy")
        {
            n = MirrorLimbPacketEncoder.EncodeLegacy(hand, joints.ToArray(), output);
        }
        else
        {
            using (var enc = MirrorLimbPacketEncoder.FromToken(token))
            {
                n = enc.Encode(hand, seq, tNs, mask, joints.ToArray(), output);
            }
        }
        using (var f = File.Create(args[1]))
        {
            f.Write(output, 0, n);
        }
        return 0;
    }
}
