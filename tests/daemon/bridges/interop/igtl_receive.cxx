// A receiving OpenIGTLink client built on the C++ reference library (libOpenIGTLink,
// the library 3D Slicer's OpenIGTLinkIF and PLUS are built on), for the bridge's
// interoperability test. Connects to HOST PORT, unpacks COUNT messages with CRC
// checks, and prints one line per message:
//   TRANSFORM <name> <sec> <nsec> <r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz>
//   POINT <name> <sec> <nsec> <n> <x y z>...
//   STRING <name> <sec> <nsec> <text>
//   OTHER <type> <name>
//   CRCFAIL <type> <name>
#include <cstdio>
#include <cstdlib>
#include <cstring>

#include "igtlClientSocket.h"
#include "igtlMessageHeader.h"
#include "igtlPointMessage.h"
#include "igtlStringMessage.h"
#include "igtlTransformMessage.h"

int main(int argc, char *argv[]) {
  if (argc != 4) {
    std::fprintf(stderr, "usage: %s HOST PORT COUNT\n", argv[0]);
    return 2;
  }
  igtl::ClientSocket::Pointer sock = igtl::ClientSocket::New();
  if (sock->ConnectToServer(argv[1], std::atoi(argv[2])) != 0) {
    std::fprintf(stderr, "cannot connect\n");
    return 1;
  }
  const int count = std::atoi(argv[3]);
  igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
  for (int i = 0; i < count; ++i) {
    header->InitPack();
    int got = sock->Receive(header->GetPackPointer(), header->GetPackSize());
    if (got != header->GetPackSize()) return 1;
    header->Unpack();
    igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
    header->GetTimeStamp(ts);
    unsigned int sec = 0, nsec = 0;
    ts->GetTimeStamp(&sec, &nsec);
    const char *type = header->GetDeviceType();
    const char *name = header->GetDeviceName();
    if (std::strcmp(type, "TRANSFORM") == 0) {
      igtl::TransformMessage::Pointer m = igtl::TransformMessage::New();
      m->SetMessageHeader(header);
      m->AllocatePack();
      sock->Receive(m->GetPackBodyPointer(), m->GetPackBodySize());
      if (!(m->Unpack(1) & igtl::MessageHeader::UNPACK_BODY)) {
        std::printf("CRCFAIL %s %s\n", type, name);
        continue;
      }
      igtl::Matrix4x4 mat;
      m->GetMatrix(mat);
      std::printf("TRANSFORM %s %u %u", name, sec, nsec);
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 4; ++c) std::printf(" %.9g", mat[r][c]);
      std::printf("\n");
    } else if (std::strcmp(type, "POINT") == 0) {
      igtl::PointMessage::Pointer m = igtl::PointMessage::New();
      m->SetMessageHeader(header);
      m->AllocatePack();
      sock->Receive(m->GetPackBodyPointer(), m->GetPackBodySize());
      if (!(m->Unpack(1) & igtl::MessageHeader::UNPACK_BODY)) {
        std::printf("CRCFAIL %s %s\n", type, name);
        continue;
      }
      int n = m->GetNumberOfPointElement();
      std::printf("POINT %s %u %u %d", name, sec, nsec, n);
      for (int k = 0; k < n; ++k) {
        igtl::PointElement::Pointer e;
        m->GetPointElement(k, e);
        igtlFloat32 pos[3];
        e->GetPosition(pos);
        std::printf(" %.9g %.9g %.9g", pos[0], pos[1], pos[2]);
      }
      std::printf("\n");
    } else if (std::strcmp(type, "STRING") == 0) {
      igtl::StringMessage::Pointer m = igtl::StringMessage::New();
      m->SetMessageHeader(header);
      m->AllocatePack();
      sock->Receive(m->GetPackBodyPointer(), m->GetPackBodySize());
      if (!(m->Unpack(1) & igtl::MessageHeader::UNPACK_BODY)) {
        std::printf("CRCFAIL %s %s\n", type, name);
        continue;
      }
      std::printf("STRING %s %u %u %s\n", name, sec, nsec, m->GetString());
    } else {
      sock->Skip(header->GetBodySizeToRead(), 0);
      std::printf("OTHER %s %s\n", type, name);
    }
    std::fflush(stdout);
  }
  sock->CloseSocket();
  return 0;
}
